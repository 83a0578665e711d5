"""The ``quadmanip`` command: run, sim, ui, mission, record, play, plan, bench.

Every node takes ``--listen ENDPOINT``, ``--connect ENDPOINT`` (both repeatable), ``--zenoh-config FILE`` and
``--robot NAME`` (default ``aliengo``). The UI, the recorder, the player and the plots live in other modules
that are imported only when their command runs; a command whose implementation is missing says so and exits 2.

    quadmanip run                          # sim node + browser UI at http://127.0.0.1:8080, one process
    quadmanip sim --headless --listen tcp/127.0.0.1:7447 [--fast] [--door FILE.toml] [--record FILE.mcap]
    quadmanip ui --connect tcp/127.0.0.1:7447 [--port 8080 --host 127.0.0.1]
    quadmanip mission squat [--connect tcp/127.0.0.1:7447] [--report FILE.json]
    quadmanip mission door --report FILE.json --record FILE.mcap --plot FILE.png --snapshots DIR
    quadmanip mission door --connect tcp/127.0.0.1:7447 [--no-reset] [--report FILE.json]   # in lock step
    quadmanip record --connect tcp/127.0.0.1:7447 --output FILE.mcap
    quadmanip play FILE.mcap [--speed 2] [--verify]
    quadmanip plan door --plot FILE.png
    quadmanip bench
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from server import bus

DEFAULT_SIM_ENDPOINT = "tcp/127.0.0.1:7447"
REPO = Path(__file__).resolve().parent.parent
COMMANDS = ("run", "sim", "ui", "mission", "record", "play", "plan", "bench")


def _try_import(name: str) -> Any | None:
    """The module, or None if it (or one of its own imports) is missing."""
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def _not_available(what: str, module: str) -> int:
    print(f"quadmanip: {what} is not available yet ({module} is missing or incomplete)", file=sys.stderr)
    return 2


# ------------------------------------------------------------------------------------------------------------------
# Arguments
# ------------------------------------------------------------------------------------------------------------------


def _bus_args(p: argparse.ArgumentParser, listen_default: str | None = None) -> None:
    bus.add_bus_arguments(p)
    if listen_default:
        for a in p._actions:
            if a.dest == "listen":
                a.help = f"Zenoh endpoint to listen on (repeatable; default {listen_default})"


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--fast", action="store_true", help="run as fast as possible instead of paced to wall time")
    p.add_argument("--speed", type=bus.speed_argument, default=1.0,
                   help="pacing: sim seconds per wall second (default 1)")
    p.add_argument("--door", metavar="FILE.toml", help="door parameters (field names of models.DoorParams)")
    p.add_argument("--record", metavar="FILE.mcap", help="record the session to MCAP")
    p.add_argument("--duration", type=float, default=None, metavar="S", help="stop after S seconds of sim time")
    p.add_argument("--controller", choices=["wbc", "joint-hold"], default="wbc",
                   help="wbc: the whole-body controller (default); joint-hold: a joint PD hold, for diagnostics")
    p.add_argument("--no-hold", action="store_true",
                   help="keep executing when an operator's liveliness is lost (default: hold the pose)")


def _ui_args(p: argparse.ArgumentParser, mod: Any) -> None:
    if mod is not None and hasattr(mod, "add_arguments"):
        mod.add_arguments(p)
    else:
        p.add_argument("--host", default="127.0.0.1", help="address to serve the UI on (default 127.0.0.1)")
        p.add_argument("--port", type=bus.port_argument, default=8080, help="UI port (default 8080)")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The argument parser; modules of other commands than ``only`` are not imported (fast ``--help``)."""
    p = argparse.ArgumentParser(prog="quadmanip", description="Teleoperate a simulated legged manipulator "
                                "(Aliengo + ViperX 300) that opens a spring-loaded door.")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    need = lambda name: only is None or only == name

    s = sub.add_parser("run", help="sim node + browser UI in one process",
                       description="The simulation node and the browser UI together (one process, two threads).")
    _bus_args(s, DEFAULT_SIM_ENDPOINT)
    _sim_args(s)
    _ui_args(s, _try_import("server.ui_node") if need("run") else None)

    s = sub.add_parser("sim", help="the simulation node", description="The simulation node: MuJoCo at 1 kHz, the "
                       "whole-body controller at 500 Hz, state at 100 Hz on the bus.")
    _bus_args(s, DEFAULT_SIM_ENDPOINT)
    s.add_argument("--headless", action="store_true", help="no browser UI (otherwise the UI runs too, if available)")
    _sim_args(s)
    _ui_args(s, _try_import("server.ui_node") if need("sim") else None)

    s = sub.add_parser("ui", help="the browser UI node", description="The browser UI; it only talks to the bus "
                       f"(default: connects to {DEFAULT_SIM_ENDPOINT}).")
    _bus_args(s)
    _ui_args(s, _try_import("server.ui_node") if need("ui") else None)

    s = sub.add_parser("mission", help="run a headless mission", description="Run a mission (a name such as door, "
                       "a FILE.toml, or a file under missions/) against an embedded sim, or against a running sim "
                       "with --connect. Exit 0 only on success.")
    _bus_args(s)
    from server import mission as mission_mod

    mission_mod.add_arguments(s)

    s = sub.add_parser("record", help="record the bus to MCAP", description="Record quadmanip/{robot}/** to MCAP "
                       f"(default: connects to {DEFAULT_SIM_ENDPOINT}).")
    _bus_args(s)
    rec = _try_import("server.recorder") if need("record") else None
    if rec is not None and hasattr(rec, "add_arguments"):
        rec.add_arguments(s)
    else:
        s.add_argument("--output", "-o", required=only is not None, metavar="FILE.mcap", help="the MCAP file to write")

    s = sub.add_parser("play", help="play back (or --verify) a recording", description="Play a recording on the "
                       f"bus (listening on {DEFAULT_SIM_ENDPOINT} by default, like a sim), or re-simulate it with --verify.")
    _bus_args(s, DEFAULT_SIM_ENDPOINT)
    pb = _try_import("server.playback") if need("play") else None
    if pb is not None and hasattr(pb, "add_arguments"):
        pb.add_arguments(s)
    else:
        s.add_argument("file", metavar="FILE.mcap", nargs=None if only is not None else "?", help="a recording")
        s.add_argument("--speed", type=float, default=1.0, help="playback speed (x real time)")
        s.add_argument("--verify", action="store_true", help="re-simulate and compare")

    s = sub.add_parser("plan", help="plan (and plot) the door task", description="Key poses of the door task from "
                       "the door's geometry, optionally plotted.")
    s.add_argument("what", choices=["door"], help="what to plan")
    s.add_argument("--door", metavar="FILE.toml", help="door parameters (field names of models.DoorParams)")
    s.add_argument("--plot", metavar="FILE.png", help="plot the plan to this file")

    s = sub.add_parser("bench", help="run every benchmarks/bench_*.py and print one merged JSON object",
                       description="Run the benchmark scripts and merge their JSON outputs.")
    s.add_argument("--only", action="append", metavar="NAME", help="only bench_NAME.py (repeatable)")
    s.add_argument("--timeout", type=bus.seconds_argument, default=1800.0,
                   help="seconds per benchmark (default 1800)")
    return p


# ------------------------------------------------------------------------------------------------------------------
# Commands
# ------------------------------------------------------------------------------------------------------------------


def _default_listen(args: argparse.Namespace) -> None:
    if not args.listen and not getattr(args, "zenoh_config", None):
        args.listen = [DEFAULT_SIM_ENDPOINT]


def cmd_sim(args: argparse.Namespace, with_ui: bool) -> int:
    """The sim node (and the UI in a thread of the same process when ``with_ui`` and available)."""
    import asyncio
    import signal

    from server import sim_node

    _default_listen(args)
    ui_mod = _try_import("server.ui_node") if with_ui else None
    if with_ui and (ui_mod is None or not hasattr(ui_mod, "UiNode")):
        print("quadmanip: the browser UI is not available yet (server.ui_node); running the sim node alone",
              file=sys.stderr)
        ui_mod = None
    try:
        from server.mission import check_duration, prepare_output

        check_duration(getattr(args, "duration", None))
        if args.record:
            prepare_output(args.record, "--record")
        sim = sim_node.build_simulation(args)
    except (ValueError, OSError) as e:
        print(f"quadmanip {args.command}: {e}", file=sys.stderr)
        return 2
    try:
        session = bus.session_from_args(args)
    except Exception as e:
        print(f"quadmanip {args.command}: cannot open the Zenoh session: {e}", file=sys.stderr)
        return 2
    node = sim_node.SimNode(sim, session, args.robot, fast=args.fast, speed=args.speed)
    ui = None
    recorder = None
    try:
        if ui_mod is not None:
            ui = ui_mod.UiNode(session, robot=args.robot, host=args.host, port=args.port,
                               help_port=getattr(args, "help_port", None),
                               shadows=not getattr(args, "no_shadows", False))
            ui.start()
            print(f"quadmanip: browser UI on {getattr(ui, 'url', f'http://{args.host}:{args.port}')}", flush=True)
        if args.record:
            rec = _try_import("server.recorder")
            if rec is None or not hasattr(rec, "start_embedded"):
                print("quadmanip: --record needs server.recorder (not available); not recording", file=sys.stderr)
            else:
                recorder = rec.start_embedded(session, args.robot, args.record, sim=sim,
                                              metadata={"recorded_by": f"quadmanip {args.command}"})
        print(f"quadmanip {args.command}: robot {args.robot}, listening on {', '.join(args.listen or ['(config)'])}"
              f"{'; connecting to ' + ', '.join(args.connect) if args.connect else ''}; "
              f"{'fast' if args.fast else f'paced at {args.speed:g}x wall time'}; Ctrl-C to stop", flush=True)

        async def runner() -> None:
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                try:
                    loop.add_signal_handler(sig, node.stop)
                except (NotImplementedError, RuntimeError, ValueError):
                    pass
            await node.run(duration=args.duration)

        asyncio.run(runner())
    except KeyboardInterrupt:
        pass
    finally:
        if recorder is not None:
            recorder.close()
        if ui is not None:
            try:
                ui.stop()
            except Exception:
                pass
        session.close()
    st = node.status()
    print(json.dumps({"t": st.t, "steps": st.steps, "missed_deadlines": st.missed_deadlines,
                      "refused_commands": st.refused_commands, "mode": st.mode}), flush=True)
    return 0


def spawn_sim(listen: str, *extra: str, robot: str | None = None, connect: str | None = None) -> subprocess.Popen:
    """``quadmanip sim --headless --listen EP [--robot R] [EXTRA...] [--connect EP2]`` in a child process of this
    Python, stdout and stderr piped as text: a node in another process, for tests and benchmarks."""
    cmd = [sys.executable, "-m", "server.cli", "sim", "--headless", "--listen", listen]
    cmd += ["--robot", robot] if robot else []
    cmd += list(extra) + (["--connect", connect] if connect else [])
    return subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def stop_process(p: subprocess.Popen, timeout: float = 30.0) -> tuple[str, str]:
    """Stop a child node as Ctrl-C would (SIGINT, if it still runs) and return its (stdout, stderr); killed if
    it has not ended within ``timeout`` s."""
    import signal

    if p.poll() is None:
        p.send_signal(signal.SIGINT)
    try:
        return p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        return p.communicate()


def _default_connect(args: argparse.Namespace) -> None:
    """Nodes that watch a sim connect to the sim's default endpoint when no endpoint or config is given."""
    if not args.listen and not args.connect and not getattr(args, "zenoh_config", None):
        args.connect = [DEFAULT_SIM_ENDPOINT]


def cmd_ui(args: argparse.Namespace) -> int:
    _default_connect(args)
    mod = _try_import("server.ui_node")
    if mod is None or not hasattr(mod, "main"):
        return _not_available("the browser UI (quadmanip ui)", "server.ui_node")
    return int(mod.main(args) or 0)


def cmd_record(args: argparse.Namespace) -> int:
    _default_connect(args)
    mod = _try_import("server.recorder")
    if mod is None or not hasattr(mod, "main"):
        return _not_available("recording (quadmanip record)", "server.recorder")
    return int(mod.main(args) or 0)


def cmd_play(args: argparse.Namespace) -> int:
    if not getattr(args, "verify", False):
        _default_listen(args)  # the player stands in for a sim: UIs connect to it as they would to a sim
    mod = _try_import("server.playback")
    if mod is None or not hasattr(mod, "main"):
        return _not_available("playback (quadmanip play)", "server.playback")
    return int(mod.main(args) or 0)


def cmd_plan(args: argparse.Namespace) -> int:
    """``quadmanip plan door [--door FILE.toml] [--plot FILE.png]``: print the key poses as JSON."""
    door_mod = _try_import("planner.door")
    if door_mod is None or not hasattr(door_mod, "door_plan"):
        return _not_available("door planning", "planner.door")
    import models

    from server.mission import prepare_output

    try:
        door = models.DoorParams.from_toml(args.door) if args.door else models.DoorParams()
        plan = door_mod.door_plan(door)
        if args.plot:
            plot_mod = _try_import("planner.plot")
            if plot_mod is None or not hasattr(plot_mod, "plot_plan"):
                return _not_available("plotting (--plot)", "planner.plot")
            plot_mod.plot_plan(plan, prepare_output(args.plot, "--plot"))
            print(f"wrote {args.plot}", file=sys.stderr)
    except (ValueError, OSError) as e:  # a bad door file, a door that cannot be planned, an unwritable plot
        print(f"quadmanip plan: {e}", file=sys.stderr)
        return 2
    print(json.dumps(_jsonable(plan), indent=1, default=str))
    return 0


def _jsonable(obj: Any, depth: int = 0) -> Any:
    """Plain-JSON view of a plan object (dataclasses, arrays, dicts, lists)."""
    import dataclasses

    import numpy as np

    if depth > 6:
        return str(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name), depth + 1) for f in dataclasses.fields(obj)}
    if isinstance(obj, np.ndarray):
        return obj.round(6).tolist()
    if isinstance(obj, dict):
        return {str(k): _jsonable(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, depth + 1) for v in obj]
    if isinstance(obj, (int, float, str, bool)) or obj is None:
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    return str(obj)


def cmd_bench(args: argparse.Namespace) -> int:
    """Run ``benchmarks/bench_*.py`` one after the other; print ``{name: their JSON}`` (errors included)."""
    scripts = sorted((REPO / "benchmarks").glob("bench_*.py"))
    if args.only:
        names = {s.stem.removeprefix("bench_") for s in scripts}
        unknown = sorted(n for n in args.only if n.removeprefix("bench_") not in names)
        if unknown:
            print(f"quadmanip bench: no benchmark named {', '.join(unknown)}; there are {', '.join(sorted(names))}",
                  file=sys.stderr)
            return 2
        scripts = [s for s in scripts if s.stem.removeprefix("bench_") in args.only or s.stem in args.only]
    out: dict[str, Any] = {}
    ok = True
    for path in scripts:
        name = path.stem.removeprefix("bench_")
        print(f"quadmanip bench: {name} ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        try:
            r = subprocess.run([sys.executable, str(path)], capture_output=True, text=True, timeout=args.timeout,
                               cwd=REPO)
        except subprocess.TimeoutExpired:
            out[name] = {"error": f"timed out after {args.timeout:g} s"}
            ok = False
            continue
        wall = time.perf_counter() - t0
        try:
            lines = [ln for ln in r.stdout.strip().splitlines() if ln.strip()]
            out[name] = json.loads(r.stdout) if r.stdout.strip().startswith("{") and r.stdout.strip().endswith("}") \
                else json.loads(lines[-1])
        except (json.JSONDecodeError, IndexError):
            out[name] = {"error": f"exit {r.returncode}, no JSON on stdout", "stderr": r.stderr[-2000:]}
            ok = False
            continue
        if r.returncode != 0:
            out[name] = {"error": f"exit {r.returncode}", "output": out[name], "stderr": r.stderr[-2000:]}
            ok = False
        elif isinstance(out[name], dict):
            out[name].setdefault("bench_wall_s", round(wall, 2))
    print(json.dumps(out, indent=1))
    return 0 if ok else 1


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point ``quadmanip``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    only = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(only if only in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        if args.command == "run":
            return cmd_sim(args, with_ui=True)
        if args.command == "sim":
            return cmd_sim(args, with_ui=not args.headless)
        if args.command == "ui":
            return cmd_ui(args)
        if args.command == "mission":
            from server import mission

            return mission.main(args)
        if args.command == "record":
            return cmd_record(args)
        if args.command == "play":
            return cmd_play(args)
        if args.command == "plan":
            return cmd_plan(args)
        if args.command == "bench":
            return cmd_bench(args)
    except KeyboardInterrupt:
        return 130
    parser.error(f"unknown command {args.command}")
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
