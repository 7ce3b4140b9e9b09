"""The status events: every event the code publishes is in ``service.publisher.STATUS_EVENTS``, and the README and
docs/zenoh.md list exactly those (found in the source by its syntax tree: ``<x>.status("name", ...)`` calls and the
``status`` callables the serve extras are given)."""

from __future__ import annotations

import ast
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _emitted() -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for path in sorted((ROOT / "service").rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if not (isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant)
                    and isinstance(node.args[0].value, str)):
                continue
            f = node.func
            name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
            if name in ("status", "_status"):
                found.setdefault(node.args[0].value, []).append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return found


def _listed(text: str, start: str, stop: str) -> set[str]:
    i = text.index(start)
    return set(re.findall(r"`([a-z_]+)`", text[i:text.index(stop, i)]))


def test_every_published_event_is_a_standard_one():
    from service.publisher import STATUS_EVENTS

    emitted = _emitted()
    assert len(emitted) >= 10, emitted  # the scan finds the serve loop's events
    assert set(emitted) - set(STATUS_EVENTS) == set(), {k: emitted[k] for k in set(emitted) - set(STATUS_EVENTS)}
    assert set(STATUS_EVENTS) - set(emitted) == set()  # none listed that nothing publishes
    assert len(STATUS_EVENTS) == len(set(STATUS_EVENTS))


def test_readme_and_zenoh_doc_list_the_events():
    from service.publisher import STATUS_EVENTS

    readme = (ROOT / "README.md").read_text()
    assert _listed(readme, "`.../status` (reliable; events", "consumers ignore unknown") == set(STATUS_EVENTS)
    zenoh = (ROOT / "docs" / "zenoh.md").read_text()
    assert _listed(zenoh, "`suture_strain/status/v1` events:", "each carries") == set(STATUS_EVENTS)
