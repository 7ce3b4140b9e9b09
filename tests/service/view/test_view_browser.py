"""``suture-strain view`` in a real browser (Debian's headless Chromium, driven by Playwright), as a person uses it.

Two real ``serve`` processes (rigs ``or1`` with previews and ``or2``) on the rendered oblique scene, paced at
12 frames/s, one ``view`` on both (``--rig-id '*'``), and the page in Chromium. Checked: the page loads and
shows both rigs; the strain shown is the last sample's within its rounding (compared with the samples a
subscriber in this test receives); the Zero button asks for confirmation, performs a tare and the
``tare_done`` event arrives; the status colour changes on the ``lost`` frames; the latency from publishing a
sample to the frame in which the page paints it (p95 <= 100 ms); the stale state when ``serve`` stops and the
recovery when it comes back. A screenshot is written (``SUTURE_VIEW_SCREENSHOT=path`` keeps a copy there:
that is how ``docs/view.png`` is made).

Without Chromium the test skips, saying how to install it; ``.ci/run`` sets ``SUTURE_REQUIRE_BROWSER=1`` (and
``./dev test`` installs Chromium when run as root), so that there a missing browser is a failure.
"""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
import zenoh

from service.zenoh_config import build_config

CHROMIUM = os.environ.get("SUTURE_CHROMIUM", "/usr/bin/chromium")
LAUNCH_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
               "--disable-background-networking", "--disable-component-update", "--disable-sync"]
FPS = 12.0
#: Colours of the strain value by status (service/view/static/view.css).
OK_RGB, LOST_RGB = "rgb(52, 210, 123)", "rgb(255, 82, 82)"


def _browser_or_skip() -> None:
    why = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError as exc:
        why = f"the playwright package is missing ({exc}); run ./dev setup"
    if why is None and not os.access(CHROMIUM, os.X_OK):
        why = (f"no Chromium at {CHROMIUM}: install Debian's with `apt-get install chromium` (./dev test does it "
               "when run as root), or point SUTURE_CHROMIUM at one")
    if why is not None:
        if os.environ.get("SUTURE_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser tests are required here (SUTURE_REQUIRE_BROWSER=1) but {why}")
        pytest.skip(why)


class Subscriber:
    """The samples and status events of one rig, as a subscriber of the service receives them."""

    def __init__(self, ep: str, rig: str) -> None:
        import json

        self.samples: dict[int, dict] = {}
        self.events: list[dict] = []
        self._lock = threading.Lock()
        self.session = zenoh.open(build_config(mode="client", connect=[ep], connect_timeout_s=-1))

        def on_strain(s: zenoh.Sample) -> None:
            d = json.loads(s.payload.to_bytes())
            with self._lock:
                self.samples[d["seq"]] = d

        def on_status(s: zenoh.Sample) -> None:
            with self._lock:
                self.events.append(json.loads(s.payload.to_bytes()))

        self.subs = [self.session.declare_subscriber(f"suture_strain/{rig}/v1/strain", on_strain),
                     self.session.declare_subscriber(f"suture_strain/{rig}/v1/status", on_status)]

    def event_names(self, after: int = 0) -> list[str]:
        with self._lock:
            return [e["event"] for e in self.events[after:]]

    def close(self) -> None:
        self.session.close()


def _rig_state(page, rig: str) -> dict:
    """What the page shows of a rig, read in one go."""
    return page.evaluate("""(rig) => {
        const el = document.querySelector(`section.rig[data-rig="${rig}"]`);
        if (!el) return null;
        const v = el.querySelector('.strain-value');
        const r = window.sutureView.rigs.get(rig);
        return {last_seq: r && r.last ? r.last.seq : null, status: el.dataset.status, stale: el.dataset.stale,
                live: el.dataset.live,
                seq: v.dataset.seq === '' ? null : Number(v.dataset.seq), text: v.textContent,
                colour: getComputedStyle(v).color, banner: el.querySelector('.stale-banner').textContent,
                reply: el.querySelector('.tare-reply').textContent,
                events: [...el.querySelectorAll('.events li')].map((li) => li.dataset.event),
                cal: el.querySelector('.cal').textContent,
                preview_w: el.querySelector('.preview img').naturalWidth,
                caption: el.querySelector('.preview-caption').textContent};
    }""", rig)


def test_the_view_in_a_browser_against_two_running_services(scene, kit, tmp_path):
    _browser_or_skip()
    from playwright.sync_api import sync_playwright

    ep_a, ep_b, http_port = kit.loopback(), kit.loopback(), kit.free_port()
    serve_a = ["serve", *kit.source_args(scene, fps=FPS), "--realtime", "--rig-id", "or1", "--listen", ep_a,
               "--preview-hz", "5", "--wait-subscriber", "--wait-timeout-s", "60", "--tare-frames", "10"]
    serve_b = ["serve", *kit.source_args(scene, fps=FPS), "--realtime", "--rig-id", "or2", "--listen", ep_b,
               "--wait-subscriber", "--wait-timeout-s", "60"]
    url = f"http://127.0.0.1:{http_port}/"
    with kit.cli(tmp_path, "view", "view", "--mode", "peer", "--connect", ep_a, "--connect", ep_b,
                 "--http", f"127.0.0.1:{http_port}") as view, \
            kit.cli(tmp_path, "serveA", *serve_a) as a, kit.cli(tmp_path, "serveB", *serve_b) as b, \
            sync_playwright() as pw:
        sub = Subscriber(ep_a, "or1")
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)  # a fresh profile directory
        try:
            page = browser.new_page(viewport={"width": 1480, "height": 1040})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            console: list[str] = []
            page.on("console", lambda m: console.append(m.text))
            assert kit.wait_until(lambda: "open http" in (tmp_path / "view.out").read_text(), 30), view.log()
            page.goto(url)
            assert page.title() == "suture-strain view"

            # 1. both rigs appear; or1 measures (after the warm-up and its 10 tare frames)
            def ok_shown():
                s = _rig_state(page, "or1")
                return s is not None and s["status"] == "ok" and s["stale"] == "false" and _rig_state(page, "or2")
            assert kit.wait_until(ok_shown, 120, 0.1), a.log() + b.log() + view.log()

            # 2. Zero (while the suture is still unloaded): confirmation, the reply, then the tare_done event
            n_before = len(sub.events)
            page.click('section.rig[data-rig="or1"] button.zero')
            assert page.is_visible("dialog#confirm")
            page.click("dialog#confirm button.confirm-ok")
            assert kit.wait_until(lambda: "Zero accepted" in _rig_state(page, "or1")["reply"]
                                  or "Zeroed" in _rig_state(page, "or1")["reply"], 10), _rig_state(page, "or1")
            assert kit.wait_until(lambda: "tare_done" in sub.event_names(n_before), 10), sub.event_names(n_before)
            assert kit.wait_until(lambda: "tare_done" in _rig_state(page, "or1")["reply"], 5), _rig_state(page, "or1")
            assert "tare_requested" in sub.event_names(n_before)

            # 3. the strain shown is the last sample's, within its rounding (3 decimals of a percent)
            checked = 0
            for _ in range(10):
                s = _rig_state(page, "or1")
                if s["status"] == "ok" and s["seq"] in sub.samples:
                    sample = sub.samples[s["seq"]]
                    assert abs(float(s["text"]) - 100 * sample["strain"]) <= 0.0005 + 1e-9, (s, sample["strain"])
                    # it is the latest the page received, and no older than 0.5 s (6 frames) of the service's latest
                    assert s["seq"] == s["last_seq"]
                    assert s["seq"] >= max(sub.samples) - 6, (s["seq"], max(sub.samples))
                    assert s["colour"] == OK_RGB
                    checked += 1
                time.sleep(0.1)
            assert checked >= 5

            # 4. a screenshot of the page in use (calibration, preview with markers, history, the tare mark)
            assert kit.wait_until(lambda: max(sub.samples, default=0) >= 132, 30)
            assert kit.wait_until(lambda: _rig_state(page, "or1")["preview_w"] == 640, 10), (_rig_state(page, "or1"),
                                                                                             console, a.log())
            s = _rig_state(page, "or1")
            assert "markers" in s["caption"] and "5.500 mm" in s["cal"], s
            shot = tmp_path / "view.png"
            page.screenshot(path=str(shot))
            if os.environ.get("SUTURE_VIEW_SCREENSHOT"):  # docs/view.png: the header and the first rig, 256 colours
                from PIL import Image

                box = page.evaluate("document.querySelector('section.rig').getBoundingClientRect().bottom")
                with Image.open(shot) as im:
                    im = im.crop((0, 0, im.width, int(box) + 12)).convert("RGB")
                    im.quantize(256, method=Image.Quantize.MEDIANCUT).save(os.environ["SUTURE_VIEW_SCREENSHOT"],
                                                                           optimize=True)

            # 5. the lost frames (150-155, blank): the status colour changes
            # (checked on the snapshot that shows `lost`: the blank frames last 0.5 s, and on a loaded machine a
            # second read can already show the next ok frame)
            lost_seen: list[dict] = []

            def lost_shown():
                st = _rig_state(page, "or1")
                if st["status"] == "lost":
                    lost_seen.append(st)
                return bool(lost_seen)

            assert kit.wait_until(lost_shown, 30), _rig_state(page, "or1")
            s = lost_seen[0]
            assert s["colour"] == LOST_RGB and s["text"] == "LOST", s

            # 6. latency: sample published -> the frame that paints it
            lat = page.evaluate("window.sutureView.latencies.filter((l) => l.rig === 'or1').map((l) => l.ms)")
            assert len(lat) >= 100
            p50, p95, p_max = np.percentile(lat, 50), np.percentile(lat, 95), max(lat)
            print(f"\nview latency publish -> shown over {len(lat)} samples: p50 {p50:.1f} ms, p95 {p95:.1f} ms, "
                  f"max {p_max:.1f} ms")
            assert p95 <= 100.0, (p50, p95, p_max)

            # 7. serve stops: the stale state (liveliness token gone) within a second or so; or2 stays live
            t_stop = time.monotonic()
            assert a.stop() == 130  # SIGTERM: interrupted (README exit codes)
            assert kit.wait_until(lambda: _rig_state(page, "or1")["stale"] == "true", 5), _rig_state(page, "or1")
            stale_after_s = time.monotonic() - t_stop
            s = _rig_state(page, "or1")
            assert "STALE" in s["banner"] and "liveliness" in s["banner"], s
            assert _rig_state(page, "or2")["stale"] == "false"
            print(f"stale shown {stale_after_s:.2f} s after SIGTERM to serve (including its shutdown)")

            # 8. ... and recovery when it comes back (a new run: seq from 0 again)
            with kit.cli(tmp_path, "serveA2", *serve_a) as a2:
                assert kit.wait_until(lambda: _rig_state(page, "or1")["stale"] == "false", 90), a2.log()
                assert _rig_state(page, "or1")["live"] == "live"
            assert errors == []
        finally:
            browser.close()
            sub.close()


def test_the_page_says_when_zenoh_cannot_be_reached_and_the_rig_has_not_appeared(kit, tmp_path):
    _browser_or_skip()
    from playwright.sync_api import sync_playwright

    ep, http_port = kit.loopback(), kit.free_port()  # nothing listens at ep
    with kit.cli(tmp_path, "view", "view", "--rig-id", "ghost", "--connect", ep, "--http", f"127.0.0.1:{http_port}"), \
            sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        try:
            page = browser.new_page()
            assert kit.wait_until(lambda: _try_goto(page, f"http://127.0.0.1:{http_port}/"), 30)

            def shown():
                banner = page.text_content("#banner") if page.is_visible("#banner") else ""
                return f"cannot reach the Zenoh endpoint {ep}" in banner
            assert kit.wait_until(shown, 20), page.content()[:2000]
            s = _rig_state(page, "ghost")
            assert s["live"] == "waiting" and "waiting for rig ghost: no liveliness token and no sample" in s["banner"]
            assert page.is_disabled('section.rig[data-rig="ghost"] button.zero')
        finally:
            browser.close()


def _try_goto(page, url: str) -> bool:
    try:
        page.goto(url)
        return True
    except Exception:  # noqa: BLE001 - the view is still starting
        return False
