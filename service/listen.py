"""``suture-strain listen``: print the strain samples of one rig (or all) as they arrive.

One line per sample: ``--format json`` prints the sample as a valid ``suture_strain/v1`` record (strain as
a fraction; where and when it was received in its ``received`` field), ``--format table`` a human line with
the strain in **percent**. Status events are printed too (``--status``) as ``# <rig> <event> ...`` lines in
the table format, or as JSON objects with ``"event"`` in JSON.

By default samples come through an advanced subscriber with history and recovery (``StrainClient``): a
listener started late first prints the samples still in the publisher's history (``serve --history-s``),
and samples missed while a router restarted are recovered, each ``seq`` once and in order. Samples that
could not be recovered are reported on stderr (and with ``--status`` as a ``samples_missed`` event line of
this listener). ``--no-history``: live samples only. Runnable as ``python -m service.listen``.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from typing import IO, Any

from service.zenoh_config import DEFAULT_CONNECT, endpoint, seconds_or_forever

log = logging.getLogger(__name__)


def _fmt(value: Any, spec: str, scale: float = 1.0) -> str:
    return "-" if value is None else format(float(value) * scale, spec)


def format_table_row(sample: dict[str, Any]) -> str:
    """One human line of a sample; strain in percent (the record keeps fractions)."""
    lat = sample.get("t_receive_ns"), sample.get("t_capture_ns")
    lat_ms = (lat[0] - lat[1]) / 1e6 if None not in lat else None
    return (
        f"{sample.get('rig_id') or '?':<12} seq {sample.get('seq', '-'):>6} frame {sample.get('frame', '-'):>6} "
        f"t {_fmt(sample.get('t_s'), '8.3f')} s  {sample.get('status', '?'):<8} "
        f"strain {_fmt(sample.get('strain'), '+8.3f', 100.0)} % "
        f"+- {_fmt(sample.get('strain_sigma'), '6.3f', 100.0)} %  "
        f"L {_fmt(sample.get('length_mm'), '7.3f')} mm  angle {_fmt(sample.get('angle_deg'), '6.1f')} deg  "
        f"latency {_fmt(lat_ms, '6.2f')} ms"
        + (f"  ({sample['reason']})" if sample.get("reason") else "")
    )


def format_status_row(event: dict[str, Any]) -> str:
    """One human line of a status event."""
    extra = {k: v for k, v in event.items() if k not in ("schema", "event", "rig_id", "t_ns", "t_receive_ns")}
    return f"# {event.get('rig_id') or '?'} {event.get('event')} {json.dumps(extra, separators=(',', ':'))}"


TABLE_HEADER = "# strain in percent (records keep fractions); latency = receive - capture"
#: Schema of the events this listener itself prints (``samples_missed``), not the rig's.
LISTEN_EVENT_SCHEMA = "suture_strain/listen/v1"


def add_listen_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``suture-strain listen``."""
    p.add_argument("--rig-id", default="*", metavar="NAME", help="rig name, or '*' for every rig (default)")
    p.add_argument("--key-prefix", default=None, metavar="P", help="custom key prefix used by serve --key-prefix")
    p.add_argument("--connect", action="append", type=endpoint, default=None, metavar="ENDPOINT",
                   help=f"router or serve endpoint, repeatable (default {DEFAULT_CONNECT[0]})")
    p.add_argument("--mode", choices=("peer", "client"), default="client", help="Zenoh session mode (default client)")
    p.add_argument("--connect-timeout-s", type=seconds_or_forever, default=10.0, metavar="S",
                   help="how long to wait for the endpoint at start (s; -1 forever)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE.json5",
                   help="full Zenoh configuration (e.g. TLS root_ca_certificate); options are applied on top")
    p.add_argument("--format", choices=("json", "table"), default="table", help="output format (default table)")
    p.add_argument("--status", action="store_true", help="also print status events")
    p.add_argument("--count", type=int, default=None, metavar="N", help="exit after N samples")
    p.add_argument("--timeout-s", type=float, default=None, metavar="S",
                   help="exit when no sample arrived for S seconds (default: run until interrupted)")
    p.add_argument("--latest", action="store_true",
                   help="with --no-history: first print the latest sample of each rig (late joiner)")
    p.add_argument("--no-history", dest="history", action="store_false",
                   help="a plain subscriber: live samples only (default: the samples still in each rig's history "
                        "first, and samples missed during a reconnection recovered)")


def run_listen(args: argparse.Namespace, *, out: IO[str] | None = None) -> int:
    """Run ``suture-strain listen``; returns 0, or 130 when interrupted (Ctrl-C)."""
    from service.client import StrainClient, record_of  # here: the options' help loads neither numpy nor Zenoh

    out = out or sys.stdout
    lock = threading.Lock()

    def emit(line: str) -> None:
        with lock:
            out.write(line + "\n")
            out.flush()

    def on_status(event: dict[str, Any]) -> None:
        emit(json.dumps(event, separators=(",", ":")) if args.format == "json" else format_status_row(event))

    def on_sample(sample: dict[str, Any]) -> None:
        if args.format == "json":
            emit(json.dumps(record_of(sample), separators=(",", ":")))
        else:
            emit(format_table_row(sample))

    def on_miss(rig_id: str | None, n_missed: int) -> None:
        if not args.status:
            return  # StrainClient logs it on stderr
        if args.format == "json":
            emit(json.dumps({"schema": LISTEN_EVENT_SCHEMA, "event": "samples_missed", "rig_id": rig_id,
                             "missed_samples": n_missed, "t_ns": time.time_ns()}, separators=(",", ":")))
        else:
            emit(f"# {rig_id or '?'} samples_missed {n_missed} (not recoverable)")

    n = 0
    history = getattr(args, "history", True)
    connect = args.connect or list(DEFAULT_CONNECT)
    try:
        with StrainClient(args.rig_id, connect, key_prefix=args.key_prefix, mode=args.mode,
                          zenoh_config=args.zenoh_config, connect_timeout_s=args.connect_timeout_s,
                          history=history, on_miss=on_miss) as client:
            if args.format == "table":
                emit(TABLE_HEADER)
            if args.status:
                client.subscribe(on_status, topic="status")
            it = client.samples(timeout_s=args.timeout_s)
            if args.latest and history:
                log.info("--latest: the history already delivers the latest samples")
            elif args.latest:
                for sample in client.latest_all():
                    on_sample(sample)
            start = time.monotonic()
            for sample in it:
                on_sample(sample)
                n += 1
                if args.count is not None and n >= args.count:
                    break
            log.info("listen: %d samples in %.1f s", n, time.monotonic() - start)
    except KeyboardInterrupt:
        return 130
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m service.listen ...``"""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    p = argparse.ArgumentParser(prog="suture-strain listen", description=__doc__.splitlines()[0])
    add_listen_arguments(p)
    return run_listen(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
