"""Dask: no HTTP server unless --dashboard, outputs atomic across a real SIGKILL of a worker and
Ctrl-C (no temporary file left), clean shutdown (issue 12, item 4)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import psutil
import pytest

from facegraph.runtime.files import sweep_stale_temps, temp_prefix
from facegraph.runtime.mapping import local_cluster

TESTS = Path(__file__).resolve().parent


def listening(pids):
    ports = set()
    for pid in pids:
        for c in psutil.Process(pid).net_connections(kind="tcp"):
            if c.status == psutil.CONN_LISTEN:
                ports.add((c.laddr.ip, c.laddr.port))
    return ports


def test_embedded_cluster_listens_only_for_dask_unless_the_dashboard_is_asked_for():
    from distributed import Client
    before = listening([os.getpid()])
    cluster = local_cluster(n_workers=1)
    try:
        with Client(cluster) as client:
            from facegraph.runtime.mapping import _quiet_worker_plugin
            client.register_plugin(_quiet_worker_plugin())
            info = client.scheduler_info()
            comm = {int(cluster.scheduler_address.rsplit(":", 1)[1])}
            pids = [os.getpid(), *client.run(os.getpid).values()]  # nannies run in ours
            for addr, w in info["workers"].items():
                comm.add(int(addr.rsplit(":", 1)[1]))
                comm.add(int(w["nanny"].rsplit(":", 1)[1]))
            new = listening(pids) - before
            assert {ip for ip, _ in new} == {"127.0.0.1"}
            assert {port for _, port in new} == comm  # no HTTP server anywhere
    finally:
        cluster.close()
    cluster = local_cluster(n_workers=1, dashboard=True)
    try:
        link = cluster.dashboard_link
        assert link.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(link.replace("/status", "/health"), timeout=10) as r:
            assert r.status == 200
    finally:
        cluster.close()


def test_stale_temporary_files_of_dead_writers_are_swept(tmp_path):
    target = tmp_path / "out.mp4"
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        alive = tmp_path / f".out.mp4.{proc.pid}.abc.mp4"
        alive.write_text("x")
        dead_pid = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                                  capture_output=True, text=True).stdout.strip()
        dead = tmp_path / f".out.mp4.{dead_pid}.def.mp4"
        dead.write_text("x")
        mine = tmp_path / (temp_prefix(target) + "ghi.mp4")
        mine.write_text("x")
        (tmp_path / ".out.mp4.lock").write_text("")
        assert sweep_stale_temps(target) == [dead]
        assert alive.exists() and mine.exists() and not dead.exists()
    finally:
        proc.kill()
        proc.wait()


def map_graph(tmp_path, seconds):
    g = tmp_path / "m.json"
    g.write_text(json.dumps({"facegraph": 1, "params": {"item": "a"}, "nodes": {
        "w": {"type": "test.slowfile",
              "params": {"path": "out/${item}.txt", "text": "${item}", "seconds": seconds}}}}))
    return g


def run_cli(args, cwd):
    env = dict(os.environ, PYTHONPATH=str(TESTS), FACEGRAPH_PLUGINS="testnodes=runtime_testnodes",
               FACEGRAPH_DISABLE_PLUGINS="facegraph", FACEGRAPH_CACHE=str(cwd / "cache"))
    return subprocess.Popen([sys.executable, "-m", "facegraph", *map(str, args)], cwd=cwd,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def wait_for_temp(folder, proc, timeout=120):
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None:
        temps = list(Path(folder).glob(".*.part")) if Path(folder).is_dir() else []
        if temps:
            return temps
        time.sleep(0.05)
    raise AssertionError(f"no temporary file appeared (exit {proc.poll()})")


@pytest.mark.slow
def test_sigkill_of_a_dask_worker_mid_write_leaves_no_temporary_file(tmp_path, procs):
    proc = run_cli(["run", map_graph(tmp_path, 3.0), "--map", "item=a,b", "--executor", "dask",
                    "--quiet", "--no-cache"], tmp_path)
    procs.append(proc)
    temp = wait_for_temp(tmp_path / "out", proc)[0]
    victim = int(temp.name.split(".")[3])  # .a.txt.PID.xxxx.part: the writer's pid
    assert victim != proc.pid
    os.kill(victim, signal.SIGKILL)
    out, err = proc.communicate(timeout=240)
    assert proc.returncode == 0, out + err  # the task was retried on a fresh worker
    assert "Traceback" not in err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == ["a.txt", "b.txt"]
    assert (tmp_path / "out" / "a.txt").read_text() == "a"


@pytest.mark.slow
def test_ctrl_c_during_a_dask_map_leaves_no_temporary_file(tmp_path, procs):
    proc = run_cli(["run", map_graph(tmp_path, 60.0), "--map", "item=a,b", "--executor", "dask",
                    "--quiet", "--no-cache"], tmp_path)
    procs.append(proc)
    wait_for_temp(tmp_path / "out", proc)
    t0 = time.perf_counter()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    seconds = time.perf_counter() - t0
    assert proc.returncode == 130, err
    assert "Traceback" not in err and seconds < 15, (seconds, err)
    assert list((tmp_path / "out").iterdir()) == []  # nothing partial, no temporary file


def test_embedded_workers_use_one_core_each_and_load_plugins_once():
    """The embedded cluster has a worker per core, so each worker's own thread pools (BLAS,
    OpenCV, x264, FFmpeg, process_map) are set to one thread; a worker loads the plugin
    environment once, not once per item."""
    from distributed import Client
    from facegraph.runtime import mapping
    cluster = local_cluster(n_workers=1)
    try:
        with Client(cluster) as client:
            env = client.run(lambda: {k: os.environ.get(k) for k in mapping.WORKER_ENV})
            assert list(env.values()) == [mapping.WORKER_ENV]

            def envs_after_two_loads():
                from facegraph.runtime import mapping as m
                spec = {"extra": [], "entry_points": False}
                key = json.dumps(spec, sort_keys=True, default=str)
                m._WORKER_ENVS.pop(key, None)
                first = m._dask_task({"facegraph": 1, "nodes": {}}, None, [], None, spec, False,
                                     None, os.getcwd(), "batch")
                env1 = m._WORKER_ENVS[key]
                m._dask_task({"facegraph": 1, "nodes": {}}, None, [], None, spec, False, None,
                             os.getcwd(), "batch")
                return first["ok"] is not None and m._WORKER_ENVS[key] is env1
            assert list(client.run(envs_after_two_loads).values()) == [True]
    finally:
        cluster.close()


def test_the_embedded_cluster_starts_beside_the_command_with_its_workers_warm():
    """`--map ... --executor dask` starts the cluster in a background thread at once
    (mapping.EarlyCluster), so its workers spawn and load the plugins while the command loads
    its own and reads the graph; closing it stops every process it started."""
    from facegraph.runtime import mapping
    early = mapping.EarlyCluster()
    cluster, client = early.get()
    pids = list(client.run(os.getpid).values())
    assert len(pids) == 2 and all(client.run(lambda: bool(mapping._WORKER_ENVS)).values())
    early.close()
    assert early.cluster is None and early.client is None

    def alive():
        out = []
        for p in pids:
            try:
                if psutil.Process(p).status() != psutil.STATUS_ZOMBIE:
                    out.append(p)
            except psutil.NoSuchProcess:
                pass
        return out
    deadline = time.time() + 30
    while time.time() < deadline and alive():
        time.sleep(0.1)
    assert not alive()


def test_an_invalid_mapped_graph_is_reported_without_waiting_for_the_cluster(
        cli, tmp_path, capsys, monkeypatch):
    """`--map ... --executor dask` with a graph that has a problem (for every item), or a
    graph file that does not parse, reports it at once: the run does not wait for the early
    cluster to start (several seconds), which closes in the background meanwhile. Here the
    real cluster's start is held back until the command has returned."""
    import threading
    from facegraph.runtime import mapping
    release, made, failed = threading.Event(), [], []
    real = mapping.local_cluster

    def held_back(*args, **kwargs):
        release.wait(120)
        try:   # a start that fails (a loaded machine) is the cluster's thread's error, not ours
            made.append(real(*args, **kwargs))
        except Exception as exc:
            failed.append(exc)
            raise
        return made[-1]
    monkeypatch.setattr(mapping, "local_cluster", held_back)
    closers = []
    real_close = mapping.EarlyCluster.close

    def close(self, wait=True):
        real_close(self, wait)
        if not wait:
            closers.append(self.closer)
    monkeypatch.setattr(mapping.EarlyCluster, "close", close)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"facegraph": 1, "params": {"clip": "bbaf2n"}, "nodes": {
        "src": {"type": "io.read_video",
                "params": {"path": "data:grid_s1/video/${clip}.mpg", "nope": 3}}}}))
    broken = tmp_path / "broken.json"
    broken.write_text('{"facegraph": 1, "nodes": {')
    try:
        for graph, code, said in ((bad, 1, "has no parameter 'nope'"),
                                  (broken, 2, "malformed JSON")):
            result = []
            t = threading.Thread(target=lambda: result.append(cli(
                "run", graph, "--map", "clip=bbaf2n,bbaf5a", "--executor", "dask")))
            t.start()
            t.join(30)
            assert result == [code] and not made  # returned with the cluster still held back
            out = capsys.readouterr()
            assert said in out.out + out.err
    finally:
        release.set()
        for c in closers:
            c.join(120)
    # both held-back starts ended (made or failed), and what was made is closed again
    assert len(made) + len(failed) == 2 and all(c.status.name == "closed" for c in made)
