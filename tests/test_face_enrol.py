"""Any performer drives any face. Faces built by build_face as performer and as target
(clone_live.json --set source_model=DIR --set target=DIR); live enrolment (face.drive with no
performer model, --set source_model=enrol): the detector drives the target while the
performer's face is built in a child process, then AAM tracking takes over without losing a
frame; the face is kept."""

from __future__ import annotations

import time

import numpy as np
import pytest

from facegraph.nodes.face import Face, build_face
from facegraph.nodes.face.nodes_live import Drive
from facegraph.nodes.detect import detect_landmarks
from facegraph.nodes.io.media import read_video
from facegraph.nodes.retarget.measures import mouth_opening, pearson
from facegraph.runtime import Chunk, RunContext


@pytest.fixture(scope="module")
def target(data_root, tmp_path_factory):
    """The target: a face build_face made of GRID brbk7n (a woman) from her clip alone."""
    return build_face(data_root / "grid_others/video/brbk7n.mpg", name="woman")


@pytest.fixture(scope="module")
def lbax4n(data_root):
    """A face build_face made of GRID lbax4n (a man) from his clip alone."""
    return build_face(data_root / "grid_others/video/lbax4n.mpg")


@pytest.mark.parametrize("performer, target_name", [("lbax4n", "man"), ("brbk7n", "lbax4n")])
def test_faces_built_by_build_face_clone_onto_each_other(performer, target_name, target, lbax4n,
                                                         data_root, tmp_path):
    """clone_live.json (run in batch) with a face build_face made of a GRID speaker the
    project has no model of as the performer, onto the built-in man and onto another built
    face: the target's mouth opens and closes with the performer's (his own detector
    landmarks), r >= 0.8. Before the neutral-to-neutral mapping and the appended directions,
    lbax4n onto the man gave r = 0.10 (his half-open mean mouth on the man's closed one)."""
    from facegraph.runtime import default_environment
    from facegraph.runtime.batch import BatchScheduler
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.paths import project_root
    from facegraph.runtime.validate import build_graph
    from facegraph.nodes.io.writers import read_track
    video = data_root / f"grid_others/video/{performer}.mpg"
    faces = {"woman": target, "brbk7n": target, "lbax4n": lbax4n}
    for name, face in faces.items():
        face.save(tmp_path / name)
    target_spec = target_name if target_name == "man" else str(tmp_path / target_name)
    env = default_environment()
    gdoc = load_graph_doc(project_root() / "graphs" / "clone_live.json", [
        ("video", str(video)), ("paced", False), ("source_model", str(tmp_path / performer)),
        ("target", target_spec), ("out", str(tmp_path / "clone.mp4")),
        ("track", str(tmp_path / "clone.npz"))])
    BatchScheduler(env, cache_dir=tmp_path / "cache").run(build_graph(gdoc, env))
    tr = read_track(tmp_path / "clone.npz")
    frames, _, _ = read_video(video)
    det = detect_landmarks(frames)
    ok = det["ok"]
    assert len(tr["landmarks"]) == len(frames) and ok.mean() > 0.9
    r = pearson(mouth_opening(tr["landmarks"][ok]), mouth_opening(det["landmarks"][ok]))
    assert r >= 0.8, r


def _feed(node, frames, t0):
    """Feed frames one packet at a time, as the streaming scheduler does; (params, converged)."""
    Q, C = [], []
    for k, f in enumerate(frames):
        out = node.process({"frames": Chunk(f[None], [(t0 + k) * 40000], {"fps": 25.0})})
        Q.append(out["params"].data[0])
        C.append(out["converged"].data[0])
    return np.array(Q), np.array(C)


@pytest.mark.slow
def test_enrolment_switches_to_tracking_without_losing_a_frame(target, data_root, tmp_path):
    """A GRID speaker the project has no model of (lbax4n, a man), his clip replayed in a
    loop: the detector drives the target from the first frame, his face is built after 1 s,
    and tracking takes over; every frame gets a target frame, the target's mouth follows his
    in both phases, and the face is kept for next time (and works as the performer then)."""
    frames, _, _ = read_video(data_root / "grid_others/video/lbax4n.mpg")
    mouth = mouth_opening(detect_landmarks(frames)["landmarks"])
    folder = tmp_path / "enrolled"
    node = Drive({"enrol_seconds": 3.0, "enrol_face": str(folder)}, RunContext(node_id="drive"))
    target = target.aam
    node.setup({"target": target})
    try:
        Q, C = _feed(node, frames, 0)  # 3 s: enrolment, then the build runs
        phase1 = Q
        n, deadline = len(frames), time.monotonic() + 120
        while node.switch is None and time.monotonic() < deadline:  # the loop goes on
            q, c = _feed(node, frames[:25], n)
            Q, C, n = np.concatenate([Q, q]), np.concatenate([C, c]), n + 25
        assert node.switch is not None, "no switch to tracking within 120 s"
        start = n
        q, c = _feed(node, frames, n)  # one whole clip tracked
        Q, C = np.concatenate([Q, q]), np.concatenate([C, c])
        info = node.finish()["enrolment"]
    finally:
        node.close()
    assert len(Q) == len(C) == start + len(frames) and np.isfinite(Q).all()
    k = info["switch"]["frame"]
    assert 75 <= k < start and info["tracked_frames"] == len(Q) - k  # after the 3 s
    assert info["face"] == str(folder) and C[:k].mean() > 0.9  # detected before the switch
    assert c.mean() > 0.9  # tracked after the switch
    tm = mouth_opening(target.landmarks(Q))
    assert pearson(mouth_opening(target.landmarks(phase1)), mouth) > 0.7   # detector-driven
    assert pearson(tm[start:], mouth) > 0.7                                 # tracked
    # the face is a face folder: next time it is the performer, no enrolment
    face = Face.load(folder)
    assert face.report["enrolled"] and face.aam.n_shape >= 3
    again = Drive({}, RunContext(node_id="drive"))
    again.setup({"target": target, "source": face.aam})
    q, c = _feed(again, frames, 0)
    assert again.enrol is None and c.mean() > 0.9
    assert pearson(mouth_opening(target.landmarks(q)), mouth) > 0.7


@pytest.mark.slow
def test_clone_live_enrols_a_paced_fgnet_replay(target, tmp_path):
    """graphs/clone_live.json --set source_model=enrol on a 40 s cut of the FGNET recording
    replayed in real time (standing in for a camera): the switch to tracking happens, every
    frame is written or counted as a drop (none lost silently, before or after the switch), and
    the enrolled face is kept where the graph says. Whether the switch drops frames is measured
    by benchmarks/bench_face.py (enrol_switch_drops): a loaded machine drops frames anywhere."""
    import io
    from facegraph.runtime import default_environment
    from facegraph.runtime.events import Events
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.paths import project_root
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph
    target.save(tmp_path / "woman")
    n = 960  # 40 s: 5 s enrolled, the face built in a few seconds quiet, 15-27 s at load 20
    env = default_environment()
    gdoc = load_graph_doc(project_root() / "graphs" / "clone_live.json", [
        ("video", "data:talking_face/franck.mp4"), ("source_model", "enrol"),
        ("target", str(tmp_path / "woman")), ("src.stop", n), ("enrol_seconds", 5.0),
        ("enrol_face", str(tmp_path / "me")), ("out", str(tmp_path / "live.mp4"))])
    events = Events(stream=io.StringIO(), tty=False, keep=True)
    res = StreamScheduler(env, events=events, max_in_flight=2,
                          cache_dir=tmp_path / "cache").run(build_graph(gdoc, env))
    info = res.values[("drive", "enrolment")]
    assert info["switch"] is not None, info
    drops = np.array([e["t_us"] for e in events.log if e.get("event") == "drop"], int)
    written = res.stats["write"]["packets"]
    assert written + len(drops) == n and res.stats["src"]["drops"] == len(drops)
    assert res.stats["drive"]["packets"] == written and info["tracked_frames"] >= 1
    assert info["tracked_converged"] > 0.9, info  # the enrolled face tracks him
    assert info["switch"]["t_us"] not in drops  # the switch frame itself was processed
    frames, _, _ = read_video(tmp_path / "live.mp4")
    assert len(frames) == written
    assert info["face"] == str(tmp_path / "me") and Face.load(tmp_path / "me").aam.n_shape >= 3
