"""The ``sonoflow`` command line."""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from sonoflow.errors import FlowError, SonoflowError

EXIT_BAD_INPUT = 2


def _flow_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("flow", help="flow YAML file")
    p.add_argument("--seed", type=int, help="override the flow seed")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="OP.KEY=VALUE",
                   help="override one operator config value (repeatable)")


def _load(args: argparse.Namespace) -> Any:
    from sonoflow.flow import load_flow

    return load_flow(args.flow, seed=args.seed, overrides=args.overrides, clock=getattr(args, "clock", None))


def cmd_run(args: argparse.Namespace) -> int:
    from sonoflow.launcher import Launcher
    from sonoflow.timers import parse_rate
    from sonoflow.zygote import Zygote

    try:
        parse_rate(args.rate)
    except ValueError as exc:
        raise SonoflowError(str(exc)) from exc
    if args.view is not None:
        from sonoflow.view import check_port_free

        check_port_free(args.view)  # before anything starts: a taken port is a clear error, not a dead view
    if args.summary:  # shorthand for the summary sink's path: the main job's documented flag
        args.overrides.append(f"summary.path={args.summary}")
    zygote = Zygote(args.flow) if not args.no_zygote else None  # imports beside the flow check below
    try:
        flow = _load(args)
        secure = _secure_lab(args, flow)
    except BaseException:
        if zygote is not None:
            zygote.close()
        raise
    record = args.record or (flow.record.path if flow.record and not args.no_record else None)
    seed_args = ["--seed", str(flow.seed), "--clock", flow.clock, "--rate", args.rate]
    seed_args += [a for o in args.overrides for a in ("--set", o)]
    launcher = Launcher(
        flow, flow_path=args.flow, seed_args=seed_args, record_path=record,
        duration_s=args.duration if args.duration is not None else flow.duration_s,
        connect=args.connect, grace_s=args.grace, zygote=zygote, view_port=args.view, secure=secure,
    )
    code = launcher.run()
    if record and Path(record).exists():
        launcher.console.line(f"recording: {record}")
    return code


def _secure_lab(args: argparse.Namespace, flow: Any) -> Any:
    """``--secure DIR``, checked before anything starts (None without it)."""
    if args.secure is None:
        return None
    from sonoflow.protocol import RECORDER_ID
    from sonoflow.security import LAUNCHER_ID, VIEW_ID, open_lab

    recording = args.record or (flow.record is not None and not args.no_record)
    identities = [RECORDER_ID] * bool(recording) + [VIEW_ID] * (args.view is not None)
    return open_lab(args.secure, flow, identities=identities + [LAUNCHER_ID] * bool(args.connect))


def cmd_certs(args: argparse.Namespace) -> int:
    from sonoflow.security import flow_identities, make_lab, make_password_lab, parse_consoles

    flow = _load(args)
    if args.auth == "password":
        if args.host and not args.tls:
            raise SonoflowError("--host names the router in its certificate; a password lab without --tls has none")
        written = make_password_lab(flow, Path(args.out), consoles=parse_consoles(args.console),
                                    listen=args.listen, tls=args.tls, hosts=args.host)
        link = ("TLS: encrypted, the router checked by clients" if args.tls
                else "plain TCP: passwords authenticate but do not encrypt")
        print(f"wrote {len(flow_identities(flow, parse_consoles(args.console)))} passwords, the dictionary, "
              f"{written[-2].name} and {written[-1].name} to {args.out} ({link}; docs/security.md)")
        return 0
    if args.tls:
        raise SonoflowError("--tls is for --auth password (a certificate lab is always TLS)")
    written = make_lab(flow, Path(args.out), consoles=parse_consoles(args.console), hosts=args.host,
                       listen=args.listen or "tls/0.0.0.0:7447")
    print(f"wrote {len(written) - 3} certificates, the CA, {written[-2].name} and {written[-1].name} to {args.out} "
          f"(keep {Path(args.out) / 'ca.key'} private)")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    flow = _load(args)
    edges = sum(len(op.inputs) for op in flow.operators.values())
    print(f"{args.flow}: ok: flow {flow.name!r}, {len(flow.operators)} operators, {edges} inputs, seed {flow.seed}")
    if args.against is None:
        return 0
    from sonoflow.flow import load_flow
    from sonoflow.swap import format_report, swap_report

    report = swap_report(load_flow(args.against), flow)
    print(format_report(report, args.against))
    return 0 if report.ok else 1


def cmd_graph(args: argparse.Namespace) -> int:
    from sonoflow.flow import to_mermaid

    print(to_mermaid(_load(args)))
    return 0


def cmd_info(args: argparse.Namespace) -> int:
    from sonoflow.mcapio import format_info, summarize

    print(format_info(summarize(args.recording)))
    return 0


def cmd_recover(args: argparse.Namespace) -> int:
    from sonoflow.mcapio import read_recording, recover

    src = Path(args.recording)
    dst = Path(args.out) if args.out else src.with_name(src.stem + ".recovered.mcap")
    note = read_recording(src).note
    kept = recover(src, dst)
    print(f"{src}: {note}")
    print(f"wrote {dst}: kept {kept} messages")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from sonoflow.replay import flow_of_recording, format_comparisons, replay

    flow = flow_of_recording(args.recording, flow_path=args.flow, seed=args.seed, overrides=args.overrides)
    through = [t for t in args.through.split(",") if t]
    t0 = time.perf_counter()
    result = replay(args.recording, flow, through, out_path=args.out, compare=args.compare)
    wall_s = time.perf_counter() - t0
    if not result.recording.complete:
        print(f"{args.recording}: {result.recording.note}", file=sys.stderr)
    produced = sum(len(v) for v in result.outputs.values())
    speed = result.duration_ns / 1e9 / wall_s if wall_s > 0 else float("inf")
    print(f"replayed {result.messages_in} messages through {', '.join(through)} in {wall_s:.2f} s "
          f"({speed:.1f}x real time): {produced} outputs")
    if args.out:
        print(f"wrote {args.out}")
    if args.compare:
        print(format_comparisons(result))
        return 0 if result.identical else 1
    return 0


def _session_for(key: str, connect: str | None) -> Any:
    from sonoflow.launcher import runtime_file
    from sonoflow.transport import open_client

    if connect is None:
        namespace = key.split("/", 1)[0]
        marker = runtime_file(namespace)
        running = json.loads(marker.read_text()) if marker.exists() else None
        if running is None or not Path(f"/proc/{running['pid']}").exists():  # a killed launcher's marker
            raise SonoflowError(
                f"no running flow with namespace {namespace!r} found ({marker}); start one or pass --connect"
            )
        connect = running["endpoint"]
        if connect.startswith("tls/"):
            raise SonoflowError(
                f"flow {namespace!r} runs with --secure: pass --connect '{connect}#root_ca_certificate_file=...' "
                "with a console's certificate (docs/security.md)"
            )
    return open_client(connect)


def _describe(msg: Any, depth: int = 0) -> Any:
    if isinstance(msg, np.ndarray):
        head = ", ".join(f"{v:.4g}" if isinstance(v, float) else str(v) for v in msg.ravel()[:6].tolist())
        return f"<{msg.dtype} {msg.shape}: [{head}{', ...' if msg.size > 6 else ''}]>"
    fields = getattr(msg, "__dataclass_fields__", None)
    if fields is None or depth > 6:
        return msg
    return {name: _describe(getattr(msg, name), depth + 1) for name in fields if name != "__msgtype__"}


def _until_interrupted(done: threading.Event, seconds: float | None) -> None:
    previous = signal.signal(signal.SIGINT, lambda *_: done.set())
    try:
        done.wait(seconds)
    finally:
        signal.signal(signal.SIGINT, previous)


def cmd_echo(args: argparse.Namespace) -> int:
    from sonoflow.messages import decode
    from sonoflow.transport import msgtype_from_encoding, raw_attachment, unpack_attachment

    session = _session_for(args.key, args.connect)
    done = threading.Event()
    count = [0]

    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        with lock:
            if not done.is_set():
                show(sample)

    def show(sample: Any) -> None:
        att = unpack_attachment(raw_attachment(sample))
        if att is not None and att.end_of_stream:
            print(f"--- {sample.key_expr}: end of stream after {att.sequence} messages", flush=True)
            return
        msgtype = msgtype_from_encoding(sample.encoding)
        payload = sample.payload.to_bytes()
        body: Any
        try:
            body = _describe(decode(payload, msgtype)) if msgtype else f"<{len(payload)} bytes, {sample.encoding}>"
        except SonoflowError as exc:
            body = f"<undecodable: {exc}>"
        seq = f" seq {att.sequence}" if att else ""
        print(f"--- {sample.key_expr} ({msgtype}){seq}\n{body}", flush=True)
        count[0] += 1
        if args.count and count[0] >= args.count:
            done.set()

    sub = session.declare_subscriber(args.key, on_sample)
    _until_interrupted(done, args.timeout)
    sub.undeclare()
    session.close()
    return 0 if count[0] or not args.count else 1


def cmd_hz(args: argparse.Namespace) -> int:
    from sonoflow.transport import GapCounter, raw_attachment, unpack_attachment

    session = _session_for(args.key, args.connect)
    arrivals: dict[str, list[int]] = {}
    gaps = GapCounter()
    lock = threading.Lock()

    def on_sample(sample: Any) -> None:
        now = time.monotonic_ns()
        att = unpack_attachment(raw_attachment(sample))
        with lock:
            if att is not None:
                gaps.observe(str(sample.key_expr), att)
                if att.end_of_stream:
                    return
            arrivals.setdefault(str(sample.key_expr), []).append(now)

    sub = session.declare_subscriber(args.key, on_sample)
    done = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: done.set())
    t_end = time.monotonic() + args.duration if args.duration else None
    try:
        while not done.wait(args.window):
            with lock:
                for key, times in sorted(arrivals.items()):
                    recent = np.array(times[-1000:], dtype=np.int64)
                    if len(recent) < 2:
                        continue
                    dt_ms = np.diff(recent) / 1e6
                    print(f"{key}: {1000 / dt_ms.mean():8.2f} Hz  min {dt_ms.min():.2f} ms  max {dt_ms.max():.2f} ms"
                          f"  std {dt_ms.std():.2f} ms  n={len(times)}  missed={gaps.missed.get(key, 0)}", flush=True)
            if t_end is not None and time.monotonic() >= t_end:
                break
    finally:
        signal.signal(signal.SIGINT, previous)
        sub.undeclare()
        session.close()
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    from sonoflow.mcapio import read_recording
    from sonoflow.transport import SequencedPublisher, open_client

    rec = read_recording(args.recording)
    if not rec.complete:
        print(f"{args.recording}: {rec.note}", file=sys.stderr)
    if args.connect is None:
        raise SonoflowError("play needs --connect ENDPOINT (a router to publish to)")
    session = open_client(args.connect)
    pubs = {key: SequencedPublisher(session, key, msgtype) for key, msgtype in rec.channels.items()}
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    sent = 0
    try:
        t0_wall: float | None = None
        t0_log = 0
        for m in rec.messages():
            if stop.is_set():
                break
            if t0_wall is None:
                t0_wall, t0_log = time.monotonic(), m.log_time_ns
            due = t0_wall + (m.log_time_ns - t0_log) / 1e9 / args.rate
            delay = due - time.monotonic()
            if delay > 0:
                stop.wait(delay)
            pubs[m.key].put(m.payload)
            sent += 1
        for pub in pubs.values():
            pub.end()
    finally:
        signal.signal(signal.SIGINT, previous)
        session.close()
    print(f"played {sent} messages from {args.recording}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    from sonoflow.view import check_port_free, serve_recording

    check_port_free(args.port)
    stop = threading.Event()
    previous = signal.signal(signal.SIGINT, lambda *_: stop.set())
    try:
        sent = serve_recording(args.recording, port=args.port, rate=args.rate, loop=args.loop, stop=stop,
                               on_ready=lambda url: print(f"serving {args.recording} to Foxglove at {url}", flush=True))
    finally:
        signal.signal(signal.SIGINT, previous)
    print(f"sent {sent} messages")
    return 0


def cmd_compose(args: argparse.Namespace) -> int:
    from sonoflow.compose import compose_yaml

    flow = _load(args)
    if args.secure:
        from sonoflow.compose import ROUTER_SERVICE
        from sonoflow.protocol import RECORDER_ID
        from sonoflow.security import check_router_names, open_lab

        lab = open_lab(args.secure, flow, identities=[RECORDER_ID] if flow.record else [])
        if lab.tls:  # a password lab without --tls has no router certificate
            check_router_names(lab.dir, [ROUTER_SERVICE])
        text = compose_yaml(flow, args.flow, secure=args.secure, auth=lab.kind, tls=lab.tls)
    else:
        text = compose_yaml(flow, args.flow)
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")
    else:
        sys.stdout.write(text)
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from sonoflow.faults.doctor import main as doctor

    return doctor(args.profile, args.only)


def build_parser(*, package_commands: bool = True) -> argparse.ArgumentParser:
    """The whole command line; ``package_commands=False``: the runtime's own commands only (the
    packages' entry points import every operator package, ~2 s of CPU on a slow machine)."""
    parser = argparse.ArgumentParser(prog="sonoflow", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("run", help="start a flow")
    _flow_args(p)
    p.add_argument("--record", metavar="PATH", help="record every key to this MCAP file")
    p.add_argument("--no-record", action="store_true", help="ignore the flow's record section")
    p.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    p.add_argument("--connect", metavar="ENDPOINT", help="join this Zenoh router instead of embedding one")
    p.add_argument("--grace", type=float, default=5.0, metavar="S", help="grace period of each stop step")
    p.add_argument("--clock", choices=["sim", "wall"],
                   help="override the flow's clock (default: sim, or wall when an operator reads a device)")
    p.add_argument("--no-zygote", action="store_true",
                   help="start each operator as a fresh interpreter instead of forking a pre-loaded one")
    p.add_argument("--rate", default="1", metavar="R|max",
                   help="sim time: run at most R times real time, or as fast as the operators go (max)")
    p.add_argument("--summary", metavar="PATH",
                   help="write the flow's summary as JSON (same as --set summary.path=PATH)")
    p.add_argument("--view", type=int, nargs="?", const=8765, metavar="PORT",
                   help="serve every key live to Foxglove on ws://127.0.0.1:PORT (default 8765)")
    p.add_argument("--secure", metavar="DIR",
                   help="default-deny access control with the lab of `sonoflow certs`: mutual TLS, or "
                        "user/password for a lab made with --auth password")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("certs", help="make a lab CA, a certificate per process and the access policy of a flow")
    _flow_args(p)
    p.add_argument("--out", required=True, metavar="DIR", help="where to write them (an existing CA is kept)")
    p.add_argument("--console", action="append", default=[], metavar="NAME=OP.PORT",
                   help="an operator console that may publish on these inputs, e.g. console=robot.command")
    p.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="a DNS name or address the router is reached at, beside localhost (repeatable)")
    p.add_argument("--listen", default=None,
                   help="the listener of zenohd.json5 (outside router; default tls/0.0.0.0:7447, "
                        "tcp/0.0.0.0:7447 with --auth password and no --tls)")
    p.add_argument("--auth", choices=["cert", "password"], default="cert",
                   help="cert: mutual TLS with a lab CA; password: a user/password per process over plain TCP "
                        "(authenticates, does not encrypt)")
    p.add_argument("--tls", action="store_true",
                   help="with --auth password: TLS links too (a CA and the router's certificate, no client ones)")
    p.set_defaults(func=cmd_certs)

    p = sub.add_parser("check", help="validate a flow without running it")
    _flow_args(p)
    p.add_argument("--against", metavar="BASE.yaml",
                   help="also check the swap contract: every port consumed from a replaced operator of BASE "
                        "is provided with the same type (exit 1 if not)")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("graph", help="print a flow as a Mermaid graph")
    _flow_args(p)
    p.set_defaults(func=cmd_graph)

    p = sub.add_parser("info", help="summarise a recording")
    p.add_argument("recording")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("recover", help="rewrite a killed recording into a complete, indexed one")
    p.add_argument("recording")
    p.add_argument("--out", metavar="PATH")
    p.set_defaults(func=cmd_recover)

    p = sub.add_parser("replay", help="run operators on a recording's inputs, lock-step")
    p.add_argument("recording")
    p.add_argument("--flow", help="flow file (default: the flow the recording carries)")
    p.add_argument("--seed", type=int, help="default: the recorded seed")
    p.add_argument("--set", dest="overrides", action="append", default=None, metavar="OP.KEY=VALUE",
                   help="default: the recorded overrides")
    p.add_argument("--through", required=True, metavar="OP[,OP...]")
    p.add_argument("--out", metavar="NEW.mcap")
    p.add_argument("--compare", action="store_true", help="exit 1 unless outputs equal the recorded ones")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("play", help="publish a recording onto Zenoh with its recorded timing")
    p.add_argument("recording")
    p.add_argument("--rate", type=float, default=1.0)
    p.add_argument("--connect", metavar="ENDPOINT")
    p.set_defaults(func=cmd_play)

    for name, func, text in (("echo", cmd_echo, "print messages on a key"),
                             ("hz", cmd_hz, "measure the rate of a key")):
        p = sub.add_parser(name, help=text)
        p.add_argument("key", help="key expression, e.g. demo/source/signal")
        p.add_argument("--connect", metavar="ENDPOINT")
        if name == "echo":
            p.add_argument("--count", type=int, default=0, help="exit after N messages")
            p.add_argument("--timeout", type=float, help="exit after S seconds")
        else:
            p.add_argument("--window", type=float, default=1.0)
            p.add_argument("--duration", type=float)
        p.set_defaults(func=func)

    p = sub.add_parser("view", help="serve a recording to Foxglove (WebSocket) at its recorded pace")
    p.add_argument("recording")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--rate", type=float, default=1.0, help="a multiple of recorded time")
    p.add_argument("--loop", action="store_true", help="start again at the end, until interrupted")
    p.set_defaults(func=cmd_view)

    p = sub.add_parser("compose", help="write a compose file for the flow")
    _flow_args(p)
    p.add_argument("--out", metavar="PATH")
    p.add_argument("--secure", metavar="DIR", help="access control with the lab of `sonoflow certs FLOW --out DIR "
                   "--host zenoh` (mutual TLS) or of `certs --auth password [--tls --host zenoh]` "
                   "(DIR relative to the compose file)")
    p.set_defaults(func=cmd_compose)

    p = sub.add_parser("doctor", help="inject faults into small flows and print how the rig reacted (Markdown)")
    p.add_argument("--profile", choices=["quick", "full"], default="quick",
                   help="quick: a few injections per scenario; full: the counts of issue 13")
    p.add_argument("--only", metavar="NAMES",
                   help="run only these scenarios, comma-separated, e.g. operator-stop,commander-kill")
    p.set_defaults(func=cmd_doctor)

    if package_commands:
        for entry in importlib.metadata.entry_points(group="sonoflow.commands"):
            entry.load()(sub)  # e.g. simrig's ``simulate``: commands of packages built on the runtime
    return parser


def _parser_for(argv: list[str]) -> argparse.ArgumentParser:
    """Without the packages' commands when the command is the runtime's own (``run``, ``replay``,
    ...): every flow, test and restart starts this CLI, and none of those needs them."""
    parser = build_parser(package_commands=False)
    command = next((a for a in argv if not a.startswith("-")), None)
    own = {name for action in parser._actions if isinstance(action, argparse._SubParsersAction)
           for name in action.choices}
    return parser if command in own else build_parser()


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    argv = sys.argv[1:] if argv is None else argv
    args = _parser_for(argv).parse_args(argv)
    try:
        code: int = args.func(args)
        return code
    except FlowError as exc:  # already one located problem per line
        print(exc, file=sys.stderr)
        return EXIT_BAD_INPUT
    except SonoflowError as exc:
        print(f"sonoflow {args.command}: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
