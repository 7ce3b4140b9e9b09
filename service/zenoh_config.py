"""Build a :class:`zenoh.Config` for the suture-strain service and its clients.

Secure by default: a session built here listens on **loopback only**
(:data:`DEFAULT_LISTEN`), with multicast and gossip scouting **off**, so nothing is exposed on
a network interface unless the operator asks for it (``--listen tcp/0.0.0.0:7447``) or passes a
full Zenoh configuration file (``--zenoh-config FILE.json5``: TLS endpoints, access control, ...).

Layering: the configuration file (if any) is read first; then the command-line options are
applied on top of it (``--mode``, ``--listen``, ``--connect`` replace the file's values when
given). The secure defaults (loopback listen, scouting off) only fill in what neither the file
nor the command line set.

See ``docs/zenoh.md`` for the key layout and a deployment with ``zenohd`` routers and TLS.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mono_core.errors import InputError

if TYPE_CHECKING:  # zenoh is imported where a configuration is built: the options' help does not load it
    import zenoh

log = logging.getLogger(__name__)

#: Default endpoint a ``serve`` peer listens on: loopback only.
DEFAULT_LISTEN: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
#: Default endpoint ``listen`` and :class:`service.client.StrainClient` connect to.
DEFAULT_CONNECT: tuple[str, ...] = ("tcp/127.0.0.1:7447",)
MODES: tuple[str, ...] = ("peer", "client", "router")
_PROTOCOLS: tuple[str, ...] = ("tcp", "tls", "udp", "quic", "ws", "unixsock-stream")

#: Batches of the data priority's transmission queue (Zenoh's default 2, its maximum 16). An express sample
#: takes a batch of its own; with congestion control DROP, a sample that finds no free batch within
#: ``wait_before_drop`` (1 ms) is dropped: 16 let Zenoh's I/O thread fall 16 samples behind (a CPU held by
#: other processes) before that; batches are allocated lazily (memory only when used).
TX_QUEUE_DATA_BATCHES = 16

#: How often a lost connection is retried (ms): a restarted router is found again within ~2 s.
RETRY_PERIOD_INIT_MS = 200
RETRY_PERIOD_MAX_MS = 2000


def endpoint(value: str) -> str:
    """Validate a Zenoh endpoint string for argparse (``tcp/127.0.0.1:7447``, ``tls/host:port``).

    Parameters
    ----------
    value : str
        ``<protocol>/<address>[#<config>]``.

    Returns
    -------
    str
        The endpoint, unchanged.

    Raises
    ------
    argparse.ArgumentTypeError
        If the protocol or the address part is missing or unknown.
    """
    proto, sep, addr = value.partition("/")
    if not sep or not addr or proto not in _PROTOCOLS:
        raise argparse.ArgumentTypeError(
            f"bad Zenoh endpoint {value!r}: expected <protocol>/<address>, protocol one of {_PROTOCOLS}"
        )
    return value


def seconds_or_forever(text: str) -> float:
    """A timeout for argparse: a finite number of seconds > 0, or ``-1`` (wait forever).

    Raises
    ------
    argparse.ArgumentTypeError
        For anything else (0, other negative numbers, inf, NaN, not a number).
    """
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds > 0 or -1 (forever), got {text!r}") from None
    if value == -1 or (math.isfinite(value) and value > 0):
        return value
    raise argparse.ArgumentTypeError(f"expected seconds > 0 or -1 (forever), got {text!r}")


def _get(conf: zenoh.Config, key: str) -> Any:
    """The value at ``key`` as a Python object (``None`` when unset)."""
    raw = conf.get_json(key)
    return json.loads(raw) if isinstance(raw, str) else raw


def _insert(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


def build_config(
    *,
    mode: str | None = None,
    listen: Sequence[str] | None = None,
    connect: Sequence[str] | None = None,
    config_file: str | Path | None = None,
    default_listen: Sequence[str] = (),
    default_mode: str = "peer",
    connect_timeout_s: float | None = None,
) -> zenoh.Config:
    """Build a Zenoh configuration: file first, then explicit options, then secure defaults.

    Parameters
    ----------
    mode : {"peer", "client", "router"}, optional
        Session mode; overrides the file's. When neither sets it, ``default_mode``.
    listen : sequence of str, optional
        Endpoints to listen on; replaces the file's. When neither sets any, ``default_listen``
        (``serve`` passes :data:`DEFAULT_LISTEN`, loopback only; clients listen on nothing).
    connect : sequence of str, optional
        Endpoints to connect to (routers or peers); replaces the file's.
    config_file : str or Path, optional
        A full Zenoh configuration (JSON5), e.g. with TLS certificates and access control.
    default_listen : sequence of str
        See ``listen``; not applied in client mode (a client listens only on explicit ``listen``).
    default_mode : str
        See ``mode``. When ``connect`` is given and ``mode`` is not, the default is ``client``:
        a Zenoh router does not forward between *peers* that are not meshed (and gossip is off),
        so sessions that connect to a router must be clients.
    connect_timeout_s : float, optional
        Client mode: how long opening waits for a connection (``-1``: forever) before failing.

    Returns
    -------
    zenoh.Config

    Raises
    ------
    InputError
        If the file cannot be read or parsed, or ``mode`` / an endpoint is invalid.
    """
    import zenoh

    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise InputError(f"--zenoh-config: no such file: {str(path)!r}")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise InputError(f"--zenoh-config {str(path)!r}: invalid Zenoh configuration: {exc}") from exc
    else:
        conf = zenoh.Config()

    for value in [*(listen or ()), *(connect or ()), *default_listen]:
        try:
            endpoint(value)
        except argparse.ArgumentTypeError as exc:
            raise InputError(str(exc)) from exc

    if mode is None and connect and _get(conf, "mode") is None:
        default_mode = "client"
    chosen_mode = mode if mode is not None else (_get(conf, "mode") or default_mode)
    if chosen_mode not in MODES:
        raise InputError(f"mode: expected one of {MODES}, got {chosen_mode!r}")
    _insert(conf, "mode", chosen_mode)

    if listen:
        _insert(conf, "listen/endpoints", list(listen))
    elif _get(conf, "listen/endpoints") == _get(zenoh.Config(), "listen/endpoints"):
        # Zenoh's own default listens on *all* interfaces (tcp/[::]:0 for peers): never keep it.
        # A client reaches others through its router: it listens on nothing unless asked (two
        # `serve --connect` on one machine, or a local zenohd on 7447, would otherwise collide).
        _insert(conf, "listen/endpoints", [] if chosen_mode == "client" else list(default_listen))
    if connect:
        _insert(conf, "connect/endpoints", list(connect))

    # Secure defaults: no multicast announcement, no gossip, unless the file asks for them.
    if _get(conf, "scouting/multicast/enabled") is None:
        _insert(conf, "scouting/multicast/enabled", False)
    if _get(conf, "scouting/gossip/enabled") is None:
        _insert(conf, "scouting/gossip/enabled", False)
    # Keep measuring when a router is missing or restarts: never exit on a failed connect
    # (peers and routers), retry quickly.
    if chosen_mode != "client" and _get(conf, "connect/exit_on_failure") is None:
        _insert(conf, "connect/exit_on_failure", False)
    if chosen_mode == "client" and connect_timeout_s is not None:
        _insert(conf, "connect/timeout_ms", -1 if connect_timeout_s < 0 else int(round(1000 * connect_timeout_s)))
    queue_key = "transport/link/tx/queue/size/data"
    if _get(conf, queue_key) == _get(zenoh.Config(), queue_key):
        _insert(conf, queue_key, TX_QUEUE_DATA_BATCHES)
    retry = _get(conf, "connect/retry")
    if not retry or all(v is None for v in retry.values()):
        _insert(
            conf,
            "connect/retry",
            {
                "period_init_ms": RETRY_PERIOD_INIT_MS,
                "period_max_ms": RETRY_PERIOD_MAX_MS,
                "period_increase_factor": 2,
            },
        )
    log.debug(
        "zenoh config: mode=%s listen=%s connect=%s",
        chosen_mode,
        _get(conf, "listen/endpoints"),
        _get(conf, "connect/endpoints"),
    )
    return conf


def add_zenoh_arguments(
    p: argparse.ArgumentParser, *, listen_help_default: Sequence[str] = DEFAULT_LISTEN, with_listen: bool = True
) -> None:
    """Add ``--mode``, ``--listen``, ``--connect``, ``--zenoh-config`` to a parser.

    Parameters
    ----------
    p : argparse.ArgumentParser
    listen_help_default : sequence of str
        The listen default shown in the help text.
    with_listen : bool
        Whether to add ``--listen`` (clients normally do not listen).
    """
    g = p.add_argument_group("Zenoh")
    g.add_argument(
        "--mode",
        choices=("peer", "client"),
        default=None,
        help="Zenoh session mode (default: peer, or client when --connect is given: "
        "connect to a zenohd router as a client)",
    )
    if with_listen:
        g.add_argument(
            "--listen",
            action="append",
            type=endpoint,
            default=None,
            metavar="ENDPOINT",
            help=(
                "endpoint to listen on, repeatable (default: "
                + ", ".join(listen_help_default)
                + ", loopback only; none in client mode; exposing on a network is explicit, e.g. tcp/0.0.0.0:7447)"
            ),
        )
    g.add_argument(
        "--connect",
        action="append",
        type=endpoint,
        default=None,
        metavar="ENDPOINT",
        help="endpoint of a router or peer to connect to, repeatable (e.g. tcp/10.0.0.2:7447, tls/host:7447)",
    )
    g.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE.json5",
        help="a full Zenoh configuration file (TLS, access control); the options above are applied on top",
    )


def config_from_args(
    args: argparse.Namespace,
    *,
    default_listen: Sequence[str] = (),
    default_mode: str = "peer",
    connect_timeout_s: float | None = None,
) -> zenoh.Config:
    """:func:`build_config` from the options added by :func:`add_zenoh_arguments`."""
    return build_config(
        connect_timeout_s=connect_timeout_s,
        mode=getattr(args, "mode", None),
        listen=getattr(args, "listen", None),
        connect=getattr(args, "connect", None),
        config_file=getattr(args, "zenoh_config", None),
        default_listen=default_listen,
        default_mode=default_mode,
    )
