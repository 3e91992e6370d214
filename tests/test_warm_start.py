"""Warm start in one process (issue 18): the local engine's workers, with their
imports and loaded kernels, serve every job of a Python process; each job's
workers see the caller's working directory and environment of that call; a
dead idle worker is replaced; and the driver plans a job without compiling or
loading any kernel (its estimates are numpy), so the workers' start is the
only numba work before the tasks."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import numpy as np

import jobs_for_tests as J

HERE = os.path.dirname(os.path.abspath(__file__))


def _where(log_dir) -> list[tuple[int, str, str]]:
    out = []
    for name in sorted(os.listdir(log_dir)):
        pid, cwd, mark = open(os.path.join(log_dir, name)).read().split("\n")[:3]
        out.append((int(pid), cwd, mark))
    return out


def test_workers_serve_every_job_of_a_process_with_its_cwd_and_environment(tmp_path,
                                                                            monkeypatch):
    import mrviz
    from mrviz.engines import local

    local.shutdown_pool()
    runs = []
    for i, mark in enumerate(["first", "second"]):
        d = tmp_path / f"run{i}"
        d.mkdir()
        monkeypatch.chdir(d)
        monkeypatch.setenv("MRVIZ_TEST_MARK", mark)
        r = mrviz.run(J.where_job(str(d)), engine="local", workers=2)
        assert sum(len(b) for b in r.outputs) == 2
        runs.append(_where(d))
    pids = [{p for p, _, _ in run} for run in runs]
    assert pids[0] == pids[1] and os.getpid() not in pids[0]  # the same worker processes
    for i, run in enumerate(runs):
        assert {(cwd, mark) for _, cwd, mark in run} == {
            (str(tmp_path / f"run{i}"), ["first", "second"][i])}
    # an idle worker that died between jobs is replaced; the job runs as before
    killed = min(pids[0])
    os.kill(killed, 9)
    d = tmp_path / "run2"
    d.mkdir()
    r = mrviz.run(J.where_job(str(d)), engine="local", workers=2)
    assert sum(len(b) for b in r.outputs) == 2
    assert killed not in {p for p, _, _ in _where(d)}
    alive = [w for w in local._IDLE if w.proc.is_alive()]
    assert len(alive) == 2 and killed not in {w.proc.pid for w in alive}
    local.shutdown_pool()


def test_second_render_in_a_process_gives_the_inline_bytes(tmp_path):
    import mrviz

    rng = np.random.default_rng(3)
    tris = (rng.random((3000, 1, 3)) + 0.05 * rng.standard_normal((3000, 3, 3))).astype(
        np.float32)
    mrviz.render(tris, str(tmp_path / "inline.png"), size=(80, 60), engine="inline")
    for i in range(2):
        mrviz.render(tris, str(tmp_path / f"local{i}.png"), size=(80, 60), engine="local",
                     workers=2)
        assert (tmp_path / f"local{i}.png").read_bytes() == \
            (tmp_path / "inline.png").read_bytes()


def test_tile_estimate_is_the_kernels_count():
    from mrviz.camera import Camera
    from mrviz.jobs.render import RenderPlan, tiles_overlapped
    from mrviz.kernels import raster

    rng = np.random.default_rng(1)
    tris = (rng.random((4000, 1, 3)) * 4 - 2
            + 0.3 * rng.standard_normal((4000, 3, 3))).astype(np.float32)
    tris[3, 1, 2] = np.nan
    tris[7, 0, 0] = np.inf
    for zoom, az in ((1.0, 20.0), (2.5, 75.0), (40.0, 10.0)):  # the last: the eye inside
        cam = Camera.around(np.array([[-1.0, -1, -1], [1, 1, 1]]), 512, 384, azimuth=az,
                            elevation=10, zoom=zoom)
        plan = RenderPlan(512, 384, 1, 64, cam.matrix(), raster.Shading(cam.eye, cam.forward))
        r = raster.triangle_tile_ranges(tris, plan.mvp, plan.W, plan.H, plan.T)
        want = np.where(r[:, 0] <= r[:, 2], (r[:, 2] - r[:, 0] + 1) * (r[:, 3] - r[:, 1] + 1),
                        0)
        np.testing.assert_array_equal(tiles_overlapped(plan, tris), want)


DRIVER = textwrap.dedent("""
    import sys
    import numpy as np
    import mrviz
    from numba.core.registry import CPUDispatcher
    rng = np.random.default_rng(0)
    tris = (rng.random((2000, 1, 3)) + 0.05 * rng.standard_normal((2000, 3, 3))).astype(
        np.float32)
    out = sys.argv[1]
    from mrviz.io.soup import write_soup
    write_soup(out + "/s.soup", tris)
    mrviz.render(out + "/s.soup", out + "/a.png", size=(64, 48), workers=2)
    mrviz.render(out + "/s.soup", out + "/b.dzi", size=(300, 200), workers=2)
    used = sorted(f"{name}.{k}" for name, m in list(sys.modules.items())
                  if name.startswith("mrviz.") and m is not None
                  for k, v in vars(m).items()
                  if isinstance(v, CPUDispatcher) and v.__module__ == name and v.overloads)
    print("\\n".join(used))
""")


def test_the_driver_plans_a_render_without_kernels(tmp_path):
    """Planning (reading the input's header, sampling triangles, the estimates)
    loads no kernel in the driver: with workers, numba's work is theirs."""
    env = dict(os.environ, MRVIZ_SERVER="0")
    r = subprocess.run([sys.executable, "-c", DRIVER, str(tmp_path)], env=env,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "a.png").exists() and (tmp_path / "b.dzi").exists()
    # the soup's write (its sidecar's bounds) is the script's, not the job's; the DZI's
    # publish halves the levels above the reducers' blocks in the driver, after the tasks
    used = [k for k in r.stdout.split() if "soup" not in k]
    assert used == ["mrviz.kernels.downsample.halve_rgba"]


USED = textwrap.dedent("""
    import pickle, sys
    import numpy as np
    import mrviz
    from numba.core.registry import CPUDispatcher
    from mrviz.data import packaged_bunny
    from mrviz.io.soup import write_soup
    sys.path.insert(0, sys.argv[2])
    from record_kernels import KINDS

    D, kind = sys.argv[1], sys.argv[3]
    v, f = packaged_bunny()
    BUNNY = np.ascontiguousarray(v[f], np.float32)
    SOUP = D + "/bunny.soup"
    write_soup(SOUP, BUNNY)
    before = {(n, k) for n, m in list(sys.modules.items()) if n.startswith("mrviz.") and m
              for k, d in vars(m).items() if isinstance(d, CPUDispatcher) and d.overloads}
    for line in KINDS[kind]:
        exec(line)
    used = sorted((n, k, tuple(sig)) for n, m in list(sys.modules.items())
                  if n.startswith("mrviz.") and m is not None
                  for k, d in vars(m).items()
                  if isinstance(d, CPUDispatcher) and d.__module__ == n and (n, k) not in before
                  for sig in d.overloads)
    sys.stdout.buffer.write(pickle.dumps(used))
""")


def test_recorded_kernels_are_what_the_demo_job_compiles(tmp_path):
    """The precompile record of the demo's kind of job (tools/record_kernels.py)
    names exactly the kernels, with their argument types, that the job calls
    today: after a change of a kernel's signature, record again."""
    import pickle

    from mrviz.engines import kernel_cache

    kind = "render-opaque-tiles-png"
    tools = os.path.join(os.path.dirname(HERE), "tools")
    r = subprocess.run([sys.executable, "-c", USED, str(tmp_path), tools, kind],
                       env=dict(os.environ, MRVIZ_SERVER="0"), capture_output=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr.decode()
    used = {(m, k, tuple(str(t) for t in sig)) for m, k, sig in pickle.loads(r.stdout)}
    rec = {(m, k, tuple(str(t) for t in sig)) for m, k, sig in kernel_cache.recorded(kind)}
    assert len(used) >= 5
    assert rec == used, f"record again: python tools/record_kernels.py --only {kind}"


def test_repeated_renders_keep_the_same_workers(tmp_path):
    """A script rendering again and again: after the first call no worker is
    started (a kernel of the job kind's record that this input never calls
    is not a cold cache), and the pool never holds more than ``workers``."""
    import mrviz
    from mrviz.engines import local
    from mrviz.io.soup import write_soup

    local.shutdown_pool()
    rng = np.random.default_rng(3)
    tris = (rng.random((500, 1, 3)) + 0.05 * rng.standard_normal((500, 3, 3))).astype(np.float32)
    soup = str(tmp_path / "t.soup")
    write_soup(soup, tris)
    pools = []
    for i in range(3):
        mrviz.render(soup, str(tmp_path / f"o{i}.png"), size=(48, 48), workers=2)
        pools.append({w.proc.pid for w in local._IDLE})
    assert len(pools[0]) == 2 and pools[0] == pools[1] == pools[2], pools
    assert (tmp_path / "o2.png").read_bytes() == (tmp_path / "o0.png").read_bytes()
    local.shutdown_pool()
