"""``python -m ground_station``: the ground-station command line.

Only this module configures logging. Every user error (bad config, missing
file) prints one line and exits with code 2; no tracebacks.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from sprayswarm.config import ConfigError, load_mission, mission_to_toml
from sprayswarm.process import install_stop_handlers

log = logging.getLogger("ground_station")

EXIT_USAGE = 2
REPO = Path(__file__).resolve().parent.parent
PAPER_CONFIGS = [
    REPO / "config/paper/cvt.toml",
    REPO / "config/paper/consensus.toml",
    REPO / "config/paper/cvt_spray_limit.toml",
    REPO / "config/paper/consensus_spray_limit.toml",
]


class UsageError(Exception):
    """A user error: printed as one line, exit code 2."""


class _NoBar:
    """The progress bar of a quiet run: nothing to draw, so tqdm is not even imported (its
    import and monitor thread are a twentieth of a quiet `sim`'s wall time)."""

    def update(self, n: int = 1) -> None:
        pass

    def reset(self, total: int | None = None) -> None:
        pass

    def __enter__(self) -> "_NoBar":
        return self

    def __exit__(self, *exc) -> None:
        pass


def mission_progress(bar):
    """``run``'s per-tick callback: the bar, drawn from the start (0 ticks while the vehicles
    start up), is reset at the mission's first tick, so its rate is the mission's own, as the
    run's last line gives it, not one that counts the start-up (it showed "4.37 s/tick" at a
    real-time run's first tick, then crept towards 10 ticks a second)."""
    started = False

    def on_tick(rec) -> None:
        nonlocal started
        if not started:
            started = True
            bar.reset()
        bar.update(1)

    return on_tick


def _progress(total: int, desc: str, quiet: bool):
    if quiet:
        return _NoBar()
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="tick", file=sys.stderr, leave=False,
               mininterval=0.2, dynamic_ncols=True)
    return bar


def run_sim(config: Path, out: Path, overrides: list[str] | None = None, quiet: bool = False,
            figures: bool = True, worker=None) -> dict:
    """One mission with ``sim``, its outputs in ``out``. ``worker``: a reusable
    :class:`~.figure_worker.FigureWorker` the caller owns (``compare``): the figures are handed
    to it and left drawing while the caller goes on (its next :meth:`~.figure_worker.FigureWorker.submit`,
    ``overlay`` or ``close`` waits for them)."""
    from .figure_worker import take

    shared = worker is not None and figures
    if not shared:
        worker = take() if figures else None  # first, so matplotlib's import overlaps the mission
    try:
        from sprayswarm import layout
        from .outputs import figure_frame, from_sim_result, write_run
        from .simulate import simulate

        mission = load_mission(config, overrides)
        Path(out).mkdir(parents=True, exist_ok=True)  # before the mission (a bad --out fails before it), after
        # the config (a bad config leaves no empty --out behind)
        from .outputs import REPORT_PAGE, RUN_ONLY, clear_earlier_run

        clear_earlier_run(out, (*RUN_ONLY, REPORT_PAGE))
        if worker is not None:
            worker.prepare(figure_frame(mission))  # the renderers build the figures while it flies
        n_ticks = layout.tick_count(mission)
        with _progress(n_ticks, mission.name, quiet) as bar:
            res = simulate(mission, observers=[lambda rec: bar.update(1)])
        data = from_sim_result(res)
        data.summary["config"] = str(Path(config).resolve())  # found again from any directory (report, replay)
        # the mission as flown, --set overrides included, as `run` keeps it (report and replay read it first)
        (Path(out) / "mission.toml").write_text(mission_to_toml(mission))
        if shared:  # left drawing (after the run before it: submit collects that first)
            worker.submit(data, out)
            write_run(data, out, figures=False)
        else:
            write_run(data, out, figures=figures, worker=worker)
        return data.summary
    finally:
        if worker is not None and not shared:
            worker.close()


SPRAY_IN_FULL = 8
"""Up to this many UAVs the summary line gives each one's spray total; a larger swarm's gives
the sum and the largest (256 totals made a line of 1,630 characters). summary.json has them all."""


def spray_text(summary: dict) -> str:
    """The summary line's spray part: every UAV's total, or in a large swarm the sum and the
    largest with its vehicle."""
    totals = summary["spray_total"]
    if len(totals) <= SPRAY_IN_FULL:
        return "spray=" + ", ".join(f"{x:.2f}" for x in totals)
    from .compare import vehicle_ids_of

    ids = vehicle_ids_of(summary)
    top = max(range(len(totals)), key=lambda i: totals[i])
    return (f"spray={sum(totals):.2f} over {len(totals)} UAVs (most: vehicle {ids[top]}, {totals[top]:.2f}; "
            "each in summary.json)")


def cmd_sim(a) -> int:
    s = run_sim(a.config, a.out, a.set, a.quiet)
    print(f"{s['mission']}: P_max={s['P_max']:.4f} at t={s['t_max']:.3f}s, P_final={s['P_final']:.4f}, "
          f"{spray_text(s)}, mass balance error={s['mass_balance_error']:.1e}")
    print(f"wrote {a.out}/summary.json, timeseries.csv and figures")
    return 0


def cmd_compare(a, worker=None) -> int:
    """``compare``: every mission with ``sim``, then the tables and the overlay. One reusable
    figure worker (``worker``, or this command's own) draws each mission's figures while the
    next one flies, and the overlay last."""
    from .compare import comparison_markdown, run_dirs
    from .figure_worker import take
    from .outputs import load_run

    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    # validate every config first, so a bad one fails before any run
    missions = [load_mission(c, a.set) for c in a.configs]
    names = [m.name for m in missions]
    own = worker is None
    if own:
        worker = take(reusable=True)
    try:
        dirs = [out / d for d in run_dirs(a.configs, names)]
        for cfg, d in zip(a.configs, dirs):
            run_sim(cfg, d, a.set, a.quiet, worker=worker)
        runs = [load_run(d) for d in dirs]
        for r, d, name in zip(runs, dirs, names):
            if names.count(name) > 1:  # rows told apart by their folders (summary.json keeps its name)
                r.summary["label"] = d.name
        overlay = worker.overlay(runs, out / "pollutant_overlay.png")  # (after the last run's figures)
    finally:
        if own:
            worker.close()
    md = comparison_markdown([r.summary for r in runs], overlay)
    (out / "comparison.md").write_text(md)
    print(md)
    print(f"report: {out / 'comparison.md'}")
    return 0


def cmd_demo(a) -> int:
    """The four paper cases compared in one process, then consensus-CVT flown by the distributed
    stack (router, mock autopilots over MAVLink, one agent process per UAV) in lockstep."""
    from .mission_run import RunFailed

    from .figure_worker import take

    out = Path(a.out)
    worker = take(reusable=True)  # one pair of renderers for the eight missions of both comparisons
    try:
        ns = argparse.Namespace(configs=[str(p) for p in PAPER_CONFIGS], out=out / "paper", set=None, quiet=a.quiet)
        cmd_compare(ns, worker)
        from .calibrate import CALIBRATED_CONFIGS

        ns = argparse.Namespace(configs=[str(p) for p in CALIBRATED_CONFIGS], out=out / "paper_calibrated", set=None,
                                quiet=a.quiet)
        cmd_compare(ns, worker)  # the committed calibrated configs (README "Paper fidelity"); no recalibration here
    finally:
        worker.close()
    from .fidelity import write_fidelity

    fidelity = write_fidelity(out, out / "paper", out / "paper_calibrated")
    print(fidelity.read_text())
    dist = out / "distributed"
    print("\ndemo: flying consensus-CVT with the distributed stack (lockstep) ...", flush=True)
    try:
        s = run_distributed(PAPER_CONFIGS[1], dist, quiet=a.quiet, auto_ports=True)
    except RunFailed as e:
        print(f"error: distributed run failed: {e}", file=sys.stderr)
        return 1
    ref = json.loads((out / "paper" / "paper-consensus" / "summary.json").read_text())
    print(f"distributed run: P_final={s['P_final']:.6f} (one-process sim: {ref['P_final']:.6f})")
    from .report import build_report

    report = build_report(dist)
    print(f"\ndemo: the paper comparison is in {out / 'paper' / 'comparison.md'} (figures beside it), the "
          f"calibrated one in {out / 'paper_calibrated' / 'comparison.md'}, both beside the paper in {fidelity}")
    print(f"demo: the distributed run is in {dist}, its report in {report}")
    return 0


def run_distributed(config: Path, out: Path, overrides=None, quiet=False, auto_ports=False, figures=True,
                    security=None, dashboard_port=None, arm=False, external=(), insecure=False) -> dict:
    from .figure_worker import take
    from .warm import RUN_WARM, WarmPool, run_label, take_early

    # forked before any thread starts (Zenoh, the supervisor); matplotlib loads once the agents
    # have connected (the take-off), not beside the children's own imports. `python -m
    # ground_station run` made both before its own imports (figure_worker.fork_early, warm.start_early)
    worker = take(hold=True) if figures else None
    # an agent host and a bridge import while this process does (a paper case needs one each)
    warm = take_early(run_label(out)) or WarmPool(RUN_WARM, label=run_label(out))
    try:
        return _run_distributed(config, out, overrides, quiet, auto_ports, figures, security, dashboard_port, arm,
                                external, insecure, worker, warm)
    finally:
        warm.close()
        if worker is not None:
            worker.close()


WARM_MAX = 8
"""The most warm children ``run`` starts ahead (agent hosts and bridges together); the others
of a large swarm start cold, as their turn comes."""


def _top_up_warm(warm, mission, external) -> None:
    """Now that the config is read: as many warm agent processes and bridges as ``run`` will
    start (up to :data:`WARM_MAX` in all), beside the one of each it guessed."""
    from .mission_run import planned_children

    planned = planned_children(mission, external)
    bridges = min(planned["sim_bridge"], WARM_MAX // 2)
    warm.top_up("sim_bridge", bridges)
    warm.top_up("onboard", min(planned["onboard"], WARM_MAX - bridges))


def _run_distributed(config, out, overrides, quiet, auto_ports, figures, security, dashboard_port, arm, external,
                     insecure, worker, warm) -> dict:
    from sprayswarm import layout
    from .mission_run import RunFailed, RunOptions, check_external, run_mission, with_free_ports
    from .outputs import figure_frame, from_sim_result, write_run

    mission = load_mission(config, overrides)
    try:
        check_external(mission, external)
    except RunFailed as e:
        raise UsageError(f"{config}: {e}") from None
    if security is not None:  # a bad bundle is one line before anything starts (run_mission loads it again)
        from sprayswarm.security import load_bundle

        load_bundle(security)
    real = [f"{v.id} ({v.connection})" for v in mission.vehicles if v.connection != "mock"]
    if real and not arm:
        raise UsageError(f"{config}: vehicles {', '.join(real)} are real autopilots: pass --arm to confirm arming")
    if real and security is None and not insecure:
        raise UsageError(f"{config}: vehicles {', '.join(real)} are real autopilots: refusing to fly them without a "
                         "security bundle (--security DIR, from `keys`), since anyone on the network could read and "
                         "command the mission; pass --insecure to fly without one")
    if auto_ports:
        mission = with_free_ports(mission)
    _top_up_warm(warm, mission, external)
    if figures and worker is not None:
        worker.prepare(figure_frame(mission))  # built once the renderers are released, during the take-off
    n_ticks = layout.tick_count(mission)

    def draw_figures(res) -> None:  # from the ticks alone, while the vehicles land (out/ is run's)
        worker.submit(from_sim_result(res), Path(out))

    early = draw_figures if figures and worker is not None else None
    with _progress(n_ticks, f"{mission.name} ({mission.run.clock})", quiet) as bar:
        res = run_mission(mission, RunOptions(out=Path(out), quiet=quiet, progress=mission_progress(bar),
                                              security_dir=security, dashboard_port=dashboard_port, arm=arm,
                                              external=tuple(external), insecure=insecure, warm=warm,
                                              on_connected=worker.release if worker is not None else None,
                                              on_ticks_done=early))
    data = from_sim_result(res)
    data.summary["config"] = str(config)
    data.summary["mode"] = f"run/{mission.run.clock}"
    data.summary["timing_s"] = res.extra.get("timing_s", {})
    write_run(data, out, figures=figures, worker=worker)
    return data.summary


def cmd_run(a) -> int:
    from sprayswarm.vehicle_ids import parse_ids

    # (not mission_run's: that imports Zenoh, numpy and the plume before run_distributed has
    # started its warm children and renderer)
    from .supervisor import RunFailed

    try:
        external = parse_ids(a.external) if a.external is not None else []  # ("" is a bad list, not none)
    except ValueError as e:
        raise UsageError(f"--external: {e}") from None
    try:
        s = run_distributed(a.config, a.out, a.set, a.quiet, a.auto_ports, security=a.security,
                            dashboard_port=a.dashboard_port, arm=a.arm, external=external, insecure=a.insecure)
    except RunFailed as e:
        print(f"error: run failed: {e}", file=sys.stderr)
        return 1
    print(f"{s['mission']} (distributed, {s['mode']}): P_max={s['P_max']:.4f} at t={s['t_max']:.3f}s, "
          f"P_final={s['P_final']:.4f}, {spray_text(s)}")
    if s.get("timing_s"):
        from .mission_run import timing_line

        print(timing_line(s["timing_s"]))
    if s.get("aborted"):
        print(f"mission aborted by the operator: {s['aborted']}")
    print(f"wrote {a.out}/summary.json, timeseries.csv, figures, tlogs/ and zenoh_traffic.csv")
    return 0


def cmd_abort(a) -> int:
    """Tell every agent of a live mission to stop spraying and return to launch."""
    import time

    from sprayswarm import keys, wire
    from sprayswarm.zenoh_conf import client_config, dial_endpoints, open_session

    if a.config:
        mission = load_mission(a.config)
        name, router = mission.name, a.router or dial_endpoints(mission.run.router_listen)
    else:
        if not (a.mission and a.router):
            raise UsageError("abort: give CONFIG, or --mission NAME and --router ENDPOINT")
        name, router = a.mission, a.router
    tls = None
    if a.security:
        from sprayswarm.security import load_bundle, tls_endpoints

        tls = load_bundle(a.security).client_tls("ground-station")
        router = tls_endpoints(router)
    msg = wire.encode(wire.Command(kind="abort", t_s=0.0, reason=a.reason))
    try:
        with open_session(client_config(router, tls=tls)) as scope:
            # who will hear it: the agents' liveliness tokens, before it is sent (an aborting agent
            # may leave at once). A mistyped mission name reported success while the mission flew on
            alive = sorted({keys.parse(r.ok.key_expr, name).id for r in scope.session.liveliness().get(
                keys.uav_all(name, "alive"), timeout=2.0) if r.ok is not None})
            pub = scope.publisher(keys.command(name), lossless=True)
            for _ in range(a.repeat):  # a few copies: a lossy field link must not swallow it
                pub.put(msg)
                time.sleep(0.1)
    except Exception as e:  # noqa: BLE001 - zenoh raises its own error type for an unreachable router
        from sprayswarm.zenoh_conf import zerror_text

        print(f"error: abort: cannot reach the mission router {router}: {zerror_text(e)}", file=sys.stderr)
        return 1
    if not alive:
        print(f"error: abort: no agent of mission {name!r} is live on {', '.join(router)} (is the mission name "
              "right?); the abort was sent, but nothing was there to hear it", file=sys.stderr)
        return 1
    from sprayswarm.vehicle_ids import format_ids

    print(f"abort sent to mission {name!r}: every vehicle stops spraying and returns to launch "
          f"(agents live: vehicles {format_ids(alive)})")
    return 0


def cmd_router(a) -> int:
    from .router import serve

    return serve(a)


def cmd_schema(a) -> int:
    from sprayswarm.config import json_schema

    print(json.dumps(json_schema(), indent=2, sort_keys=True))
    return 0


def build_parser(core_only: bool = False) -> argparse.ArgumentParser:
    """The command line; ``core_only``: only the commands defined in this module."""
    from .argtypes import out_path, port_number

    p = argparse.ArgumentParser(prog="python -m ground_station", description=__doc__.splitlines()[0])
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="cmd", required=True)

    s = sub.add_parser("sim", help="run one mission in one process")
    s.add_argument("config", type=Path)
    s.add_argument("--out", type=out_path, required=True)
    s.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE", help="override a config field")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sim)

    c = sub.add_parser("compare", help="run several missions and tabulate them (Tables 1 and 2)")
    c.add_argument("configs", nargs="+")
    c.add_argument("--out", type=out_path, required=True)
    c.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_compare)

    d = sub.add_parser("demo", help="the four paper cases compared (what `make demo` runs)")
    d.add_argument("--out", type=out_path, default=Path("out/demo"))
    d.add_argument("--quiet", action="store_true")
    d.set_defaults(func=cmd_demo)
    r = sub.add_parser("run", help="the distributed mission: router, plume, mock autopilots, one agent per UAV")
    r.add_argument("config", type=Path)
    r.add_argument("--out", type=out_path, required=True)
    r.add_argument("--set", action="append", metavar="SECTION.FIELD=VALUE")
    r.add_argument("--auto-ports", action="store_true", help="use free loopback ports (router and mocks)")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--security", type=Path, help="mission security bundle (keys): mTLS + ACL + MAVLink signing")
    r.add_argument("--dashboard-port", type=port_number, help="serve the live dashboard on this port (0 = any)")
    r.add_argument("--arm", action="store_true", help="confirm arming; required when any vehicle is real")
    r.add_argument("--external", metavar="VEHICLES",
                   help="vehicles (e.g. 5-8) whose agents and mock autopilots run on other hosts: start nothing "
                        "for them, wait for them on the router")
    r.add_argument("--insecure", action="store_true",
                   help="fly real vehicles without a security bundle (plain Zenoh, unsigned MAVLink)")
    r.set_defaults(func=cmd_run)

    ab = sub.add_parser("abort", help="every vehicle of a live mission stops spraying and returns to launch")
    ab.add_argument("config", nargs="?", type=Path)
    ab.add_argument("--mission", help="mission name (instead of CONFIG)")
    ab.add_argument("--router", action="append", help="router endpoint (default: the mission's)")
    ab.add_argument("--reason", default="operator abort")
    ab.add_argument("--security", type=Path, help="security bundle (publishes as the ground station)")
    ab.add_argument("--repeat", type=int, default=3, help=argparse.SUPPRESS)
    ab.set_defaults(func=cmd_abort)

    ro = sub.add_parser("router", help="a stand-alone Zenoh router, e.g. an agent host's, linked to an upstream one")
    from .router import add_arguments as add_router_arguments
    add_router_arguments(ro)
    ro.set_defaults(func=cmd_router)

    sc = sub.add_parser("schema", help="print the mission JSON schema (config/schema.json)")
    sc.set_defaults(func=cmd_schema)
    if core_only:  # `sim`/`run`/...: the other commands' modules (and their imports) are not needed
        return p
    from .sweep import add_parser as add_sweep
    add_sweep(sub)
    from .calibrate import add_parser as add_calibrate
    add_calibrate(sub)
    from .report import add_parser as add_report
    add_report(sub)
    from .keys import add_parser as _add_keys_parser
    _add_keys_parser(sub)
    from .dashboard.server import add_parsers
    add_parsers(sub)
    from .vehicle_fit import add_parser as add_fit_vehicle
    add_fit_vehicle(sub)
    return p


CORE_COMMANDS = frozenset({"sim", "compare", "demo", "run", "abort", "router", "schema"})
"""Commands defined in this module: for these the parser skips importing the other commands'
modules (sweep, calibrate, report, keys, dashboard, fit-vehicle), about 0.2 s of a `sim`."""


def _command_of(argv: list[str]) -> str | None:
    """The sub-command in ``argv``: its first argument that is not an option (the top-level
    options take no values)."""
    return next((x for x in argv if not x.startswith("-")), None)


def _os_error_line(e: OSError, out) -> str:
    """One line for an OSError on a path, naming ``--out`` when the path is it or on its way."""
    path = str(e.filename)
    flag = ""
    if out is not None:
        o = os.path.abspath(str(out))
        p = os.path.abspath(path)
        if o == p or o.startswith(p.rstrip(os.sep) + os.sep) or p.startswith(o.rstrip(os.sep) + os.sep):
            flag = f"--out {out}: "
    return f"{flag}{path}: {e.strerror or e}"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(core_only=_command_of(argv) in CORE_COMMANDS)
    a = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if a.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    install_stop_handlers()  # Ctrl-C and SIGTERM end a run cleanly (children stopped, sessions closed)
    try:
        return a.func(a)
    except (ConfigError, UsageError) as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as e:  # a path that cannot be made, read or written (--out under a file, a full disk)
        if e.filename is None:
            raise
        print(f"error: {_os_error_line(e, getattr(a, 'out', None))}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        from sprayswarm.process import interrupted_exit_code

        print("interrupted", file=sys.stderr)
        return interrupted_exit_code()
    except ValueError as e:  # a bad security bundle (--security): its module loads only where one is used
        from sprayswarm.security import SecurityError

        if not isinstance(e, SecurityError):
            raise
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USAGE
