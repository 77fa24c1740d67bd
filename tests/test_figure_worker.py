"""The figure worker (ground_station.figure_worker): figures drawn in forked children are the
very bytes drawn in-process, a child that dies has its share drawn by the parent, a child's
error reaches the parent as one line, and a process with other threads does not fork.

The fork path runs in a fresh interpreter (a subprocess with one thread): a pytest worker has
threads of its own, where the worker draws in-process by design."""

import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import pytest

from ground_station.figure_worker import FigureWorker
from ground_station.figures import FIGURES, write_figures
from ground_station.outputs import load_run

REPO = Path(__file__).resolve().parent.parent
PY = sys.executable


def _sim(config: str, duration_s: float, out: Path) -> Path:
    r = subprocess.run([PY, "-m", "ground_station", "sim", config, "--out", str(out), "--quiet",
                        "--set", f"run.duration_s={duration_s}"], capture_output=True, text=True, cwd=REPO, timeout=300)
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    return _sim("config/paper/consensus.toml", 2.0, tmp_path_factory.mktemp("sim"))


@pytest.fixture(scope="module")
def inline_dir(sim_dir, tmp_path_factory):
    """sim_dir's run, read back and drawn in this process (no fork)."""
    out = tmp_path_factory.mktemp("inline")
    write_figures(load_run(sim_dir), out)
    return out


@pytest.fixture(scope="module")
def cvt_dirs(tmp_path_factory):
    """A second, different run (plain CVT), and it drawn in this process."""
    out = _sim("config/paper/cvt.toml", 1.5, tmp_path_factory.mktemp("sim_cvt"))
    inline = tmp_path_factory.mktemp("inline_cvt")
    write_figures(load_run(out), inline)
    return out, inline


def _script(body: str, sim_dir: Path, out: Path) -> subprocess.CompletedProcess:
    code = textwrap.dedent(f"""
        import os, signal, sys, threading
        from pathlib import Path
        from ground_station.figure_worker import FigureWorker
        from ground_station.outputs import load_run
        assert threading.active_count() == 1
        def report_alive(*pids):  # print the pids of those still running
            for pid in pids:
                try:
                    os.kill(pid, 0)
                    print("alive", pid)
                except ProcessLookupError:
                    pass
        data = load_run(Path({str(sim_dir)!r}))
        out = Path({str(out)!r})
    """) + textwrap.dedent(body)
    return subprocess.run([PY, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=300)


def test_the_forked_figures_are_the_bytes_drawn_in_process(sim_dir, inline_dir, tmp_path):
    r = _script("""
        w = FigureWorker(2)
        assert w.forked == 2
        print(" ".join(p.name for p in w.render(data, out)))
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == list(FIGURES)
    for name in FIGURES:
        assert (tmp_path / name).read_bytes() == (inline_dir / name).read_bytes(), name
    # and `sim` itself (its renderers forked before its imports, the first given the frame)
    # drew the same bytes from its own data, not read back
    for name in FIGURES:
        assert (sim_dir / name).read_bytes() == (inline_dir / name).read_bytes(), name


@pytest.mark.parametrize("which", [0, 1])
def test_a_dead_child_has_its_share_drawn_by_the_parent(sim_dir, inline_dir, tmp_path, which):
    """Renderer 0 (which imported matplotlib and forked renderer 1) or renderer 1 killed
    before the data comes: its share is drawn by the parent, the other's by the other."""
    r = _script(f"""
        w = FigureWorker(2)
        assert w.forked == 2
        pids = w.pids()
        ppid = int(open(f"/proc/{{pids[1]}}/stat").read().rsplit(")", 1)[1].split()[1])
        assert ppid == pids[0], (ppid, pids)  # forked from the first: one matplotlib import
        from ground_station.figures import Frame
        w.prepare(Frame.of(data))  # the first renderer builds ahead (or is the one killed)
        os.kill(pids[{which}], signal.SIGKILL)
        paths = w.render(data, out)
        print(" ".join(p.name for p in paths if p.exists()))
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == list(FIGURES)
    for name in FIGURES:
        assert (tmp_path / name).read_bytes() == (inline_dir / name).read_bytes(), name


def test_a_childs_error_reaches_the_parent_as_one_line(sim_dir, tmp_path):
    r = _script("""
        w = FigureWorker(2)
        data.summary.pop("P_max")  # the pollutant figure annotates it
        try:
            w.render(data, out)
        except RuntimeError as e:
            print("error:", e)
        else:
            print("no error")
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    line, = r.stdout.splitlines()
    assert line.startswith("error: figures ") and "pollutant.png" in line and "KeyError: 'P_max'" in line


def test_closing_without_figures_ends_the_children(sim_dir, tmp_path):
    """close() before any data stops the renderers (the first ends the one it forked): idle
    ones, and one still importing matplotlib, which a failed command need not wait for."""
    r = _script("""
        from ground_station.figure_worker import STOPPED
        w = FigureWorker(2)
        pids = w.pids()
        assert len(pids) == 2 and all(pids), pids
        w.close()
        report_alive(*pids)
        print(w.first_exit == STOPPED)
        early = FigureWorker(2)  # closed at once: the first is importing, or not yet in its code
        first = early._first
        early.close()
        report_alive(first)
        print(early.first_exit in (STOPPED, -15))
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["True", "True"] and not list(tmp_path.glob("*.png"))


def test_with_other_threads_running_it_draws_in_process(sim_dir, inline_dir, tmp_path):
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        w = FigureWorker(2)
        assert w.forked == 0
        paths = w.render(load_run(sim_dir), tmp_path)
    finally:
        stop.set()
        t.join()
    assert [p.name for p in paths] == list(FIGURES)
    for name in FIGURES:
        assert (tmp_path / name).read_bytes() == (inline_dir / name).read_bytes(), name


def test_a_held_worker_imports_matplotlib_only_once_released(sim_dir, inline_dir, tmp_path):
    """``hold=True`` (``run``): the first renderer is forked at once but loads matplotlib (its
    shared objects appear in the child's memory map) only after ``release``; then it draws the
    same bytes. Closed unreleased, it exits without loading it."""
    r = _script("""
        import select, time
        def maps(pid):
            return open(f"/proc/{pid}/maps").read()
        w = FigureWorker(2, hold=True)
        first = w._first
        time.sleep(0.5)
        assert "matplotlib" not in maps(first)
        assert select.select([w._kids[0][1]], [], [], 0.2)[0] == []  # no renderer has said its pid
        w.release()
        pids = w.pids()
        assert pids[0] == first and all(pids), pids
        assert "matplotlib" in maps(first)
        print(" ".join(p.name for p in w.render(data, out)))
        held = FigureWorker(2, hold=True)
        child = held._first
        held.close()  # unreleased: it exits at once, and close reaps it
        report_alive(child)
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == list(FIGURES)
    for name in FIGURES:
        assert (tmp_path / name).read_bytes() == (inline_dir / name).read_bytes(), name


def test_prepared_figures_are_the_bytes_of_fresh_ones(sim_dir, inline_dir, tmp_path):
    """A Prepared figure built from the run's frame before its data, drawn once data-less or not,
    writes the bytes a figure made from the data writes; one built for another run's frame
    (another mission) writes this run's figures all the same."""
    from dataclasses import replace

    from ground_station.figures import Frame, Prepared

    data = load_run(sim_dir)
    frame = Frame.of(data)
    for case, prepared, ahead in (("drawn", Prepared(frame), True), ("built", Prepared(frame), False),
                                  ("other", Prepared(replace(frame, mission="another", vehicle_ids=(7,))), True)):
        if ahead:
            assert prepared.draw() == len(FIGURES)
        out = tmp_path / case
        out.mkdir()
        assert [p.name for p in prepared.write(data, out)] == list(FIGURES)
        for name in FIGURES:
            assert (out / name).read_bytes() == (inline_dir / name).read_bytes(), (case, name)
    stop_now = Prepared(frame, ["pollutant.png"])
    assert stop_now.draw(until=lambda: True) == 0


def test_the_first_renderer_given_the_frame_draws_its_share_ahead(sim_dir, inline_dir, tmp_path):
    """prepare(frame) goes to the first renderer: once it has matplotlib it builds its share
    (the trajectory map and one other) and draws it before the data comes; then the same bytes."""
    r = _script("""
        from ground_station.figures import Frame
        w = FigureWorker(2)
        w.prepare(Frame.of(data))
        assert w.wait_ahead() == 2  # before the data comes, it has drawn its two
        print(" ".join(p.name for p in w.render(data, out)))
        print(w.drawn_ahead)
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    names, ahead = r.stdout.splitlines()
    assert names.split() == list(FIGURES) and int(ahead) == 2
    for name in FIGURES:
        assert (tmp_path / name).read_bytes() == (inline_dir / name).read_bytes(), name


@pytest.mark.parametrize("command", ["sim", "run", "compare", "demo"])
def test_the_early_helpers_are_stopped_after_a_usage_error(tmp_path, command):
    """`python -m ground_station sim` forks its renderers (`compare` and `demo` their reusable
    pair), and `run` its held renderer and its warm agent host and bridge (`python -m onboard
    --warm for OUT`), before their own imports; when the command then stops on a usage error it
    stops them too: the one-line error, and nothing left behind."""
    import uuid

    tag = uuid.uuid4().hex
    out = tmp_path / f"out-{tag}"  # in the warm children's command line, and in the renderers' (forks)
    err = tmp_path / "stderr"
    argv = [PY, "-m", "ground_station", command, "config/paper/consensus.toml", "--out", str(out), f"--bad-{tag}"]
    with err.open("w") as f:  # a file, not a pipe: run() returns when the command exits, not its last holder
        r = subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=f, cwd=REPO, timeout=60)
    assert r.returncode == 2 and f"--bad-{tag}" in err.read_text().splitlines()[-1]
    left = subprocess.run(["pgrep", "-f", "--", tag], capture_output=True, text=True)
    assert left.stdout == "", left.stdout


def test_run_starts_its_warm_children_from_its_arguments(tmp_path):
    """warm.start_early reads `run`'s --out (either spelling) and starts one warm agent host and
    one bridge labelled for it, which run's take_early then hands out (once, and only for that
    label); anything but `run` with an --out starts nothing; discard_early ends them."""
    from ground_station import warm

    for argv in (["sim", "c.toml", "--out", str(tmp_path)], ["run", "c.toml"], ["run", "--help", "--out", "x"]):
        warm.start_early(argv)
        assert warm._early is None, argv
    warm.start_early(["run", "c.toml", f"--out={tmp_path}"])
    assert warm.take_early(warm.run_label(tmp_path / "elsewhere")) is None  # another run's label: ended
    warm.start_early(["run", "c.toml", "--out", str(tmp_path)])
    pool = warm._early
    procs = [p for idle in pool._idle.values() for p in idle]
    assert sorted(pool._started.items()) == [("onboard", 1), ("sim_bridge", 1)]
    for p in procs:
        assert p.args[-2:] == list(warm.run_label(tmp_path))
    assert warm.take_early(warm.run_label(tmp_path)) is pool and warm.take_early(warm.run_label(tmp_path)) is None
    warm._early = pool
    warm.discard_early()
    assert all(p.poll() is not None for p in procs) and warm._early is None


def test_a_reusable_worker_draws_run_after_run_while_the_next_one_flies(sim_dir, inline_dir, cvt_dirs, tmp_path):
    """compare/demo: one reusable worker for every mission. Each run is prepared (its frame),
    submitted and left drawing; the next submit, the overlay and close collect what is left.
    Three runs of two missions, then the overlay: every file is the bytes drawn in-process,
    with one matplotlib import (the same two renderers), and the renderers exit cleanly."""
    from ground_station.figures import overlay_pollutant

    cvt_dir, cvt_inline = cvt_dirs
    r = _script(f"""
        from ground_station.figures import Frame
        cvt = load_run(Path({str(cvt_dir)!r}))
        w = FigureWorker(2, reusable=True)
        pids = w.pids()
        for k, d in enumerate([data, cvt, data]):
            (out / str(k)).mkdir()
            w.prepare(Frame.of(d))
            w.submit(d, out / str(k))  # (the run before is collected here first)
        print(w.overlay([data, cvt], out / "overlay.png").name)
        print(w.pids() == pids, w.runs)
        w.close()
        report_alive(*pids)
        print("exit", w.first_exit)
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["overlay.png", "True", "3", "exit", "0"]
    for k, ref in enumerate([inline_dir, cvt_inline, inline_dir]):
        for name in FIGURES:
            assert (tmp_path / str(k) / name).read_bytes() == (ref / name).read_bytes(), (k, name)
    overlay_pollutant([load_run(sim_dir), load_run(cvt_dir)], tmp_path / "inline_overlay.png")
    assert (tmp_path / "overlay.png").read_bytes() == (tmp_path / "inline_overlay.png").read_bytes()


@pytest.mark.parametrize("which", [0, 1])
def test_a_reusable_worker_that_loses_a_renderer_draws_its_share_here_from_then_on(
        sim_dir, inline_dir, cvt_dirs, tmp_path, which):
    """A renderer killed between two runs: the second run and the overlay are complete, the
    dead one's share drawn in this process, the living one's by it."""
    cvt_dir, cvt_inline = cvt_dirs
    r = _script(f"""
        cvt = load_run(Path({str(cvt_dir)!r}))
        w = FigureWorker(2, reusable=True)
        pids = w.pids()
        (out / "0").mkdir(); (out / "1").mkdir()
        w.render(data, out / "0")
        os.kill(pids[{which}], signal.SIGKILL)
        print(" ".join(p.name for p in w.render(cvt, out / "1") if p.exists()))
        print(w.overlay([data], out / "overlay.png").exists())
        w.close()
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == [*FIGURES, "True"]
    for k, ref in enumerate([inline_dir, cvt_inline]):
        for name in FIGURES:
            assert (tmp_path / str(k) / name).read_bytes() == (ref / name).read_bytes(), (k, name)


def test_a_worker_that_is_not_reusable_refuses_a_second_run(sim_dir, tmp_path):
    r = _script("""
        w = FigureWorker(2)
        w.submit(data, out)
        try:
            w.submit(data, out)
        except RuntimeError as e:
            print(e)
        w.collect()
    """, sim_dir, tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "FigureWorker.submit: a worker that is not reusable draws one run"


def test_a_reusable_worker_in_a_process_with_threads_draws_every_run_here(sim_dir, inline_dir, cvt_dirs, tmp_path):
    """No fork where other threads run (this pytest worker has some): a reusable worker then
    draws each run, and the overlay, in this process, the same bytes."""
    from ground_station.figures import Frame, overlay_pollutant

    cvt_dir, cvt_inline = cvt_dirs
    runs = [load_run(sim_dir), load_run(cvt_dir)]
    stop = threading.Event()
    t = threading.Thread(target=stop.wait)
    t.start()
    try:
        w = FigureWorker(2, reusable=True)
        assert w.forked == 0
        for k, d in enumerate(runs):
            (tmp_path / str(k)).mkdir()
            w.prepare(Frame.of(d))
            w.submit(d, tmp_path / str(k))
        w.overlay(runs, tmp_path / "overlay.png")
        w.close()
    finally:
        stop.set()
        t.join()
    for k, ref in enumerate([inline_dir, cvt_inline]):
        for name in FIGURES:
            assert (tmp_path / str(k) / name).read_bytes() == (ref / name).read_bytes(), (k, name)
    overlay_pollutant(runs, tmp_path / "inline_overlay.png")
    assert (tmp_path / "overlay.png").read_bytes() == (tmp_path / "inline_overlay.png").read_bytes()


@pytest.mark.parametrize("n", [4, 16, 17, 256])
def test_figures_name_each_uav_up_to_16_and_none_in_a_larger_swarm(n):
    """A legend of 256 UAVs ran off the figure and over its axes: above 16 the figures name no
    UAV, the title says how many there are, and the map's legend keeps the sources."""
    from ground_station.figures import LEGEND_MAX_UAVS, Frame, Prepared

    frame = Frame("m", tuple(range(1, n + 1)), (1.0, 1.0), ((0.8, 0.2),), False)
    prepared = Prepared(frame)
    for name, (fig, painter) in zip(prepared.names, prepared._figs):
        ax = fig.axes[0]
        legend = ax.get_legend()
        texts = [] if legend is None else [t.get_text() for t in legend.get_texts()]
        uavs = [t for t in texts if t.startswith("UAV ")]
        if name == "pollutant.png":
            continue
        assert len(uavs) == (n if n <= LEGEND_MAX_UAVS else 0), (name, texts)
        title = ax.get_title()
        assert (f"({n} UAVs)" in title) == (n > LEGEND_MAX_UAVS), (name, title)
        if name == "trajectories.png":
            assert "source (t=0)" in texts
