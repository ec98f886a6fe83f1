"""Any face: building a face from one unlabelled recording, and cloning from a performer who is
not GRID s1 (issue 13).

    python benchmarks/run.py face [--quick]

Figures
-------
build_face_rtf                  seconds of recording per second of build_face (FGNET frames
                                0-2399, 100 s; quick: 0-749), on 2 cores
face_track_error_iod_fgnet      a face built by build_face from FGNET frames 0-2399 tracks frames
                                2400-4799 (never seen); mean error / IOD at their shipped
                                labels (dlib's, every 24th frame)
face_track_error_iod_fgnet_labels   the same for a model built from the shipped labels of
                                frames 0-2399 (100 frames): the comparison (aim: within 10%)
face_track_error_iod_grid_others    mean over the 10 grid_others speakers: build_face from the
                                clip without its 5 labelled frames, the clip tracked, scored
                                at those 5 labels
face_track_error_iod_grid_others_labels   a model from the same 5 labels (its own training
                                frames: an optimistic comparison)
clone_other_performer_mouth_corr  FGNET (the build_face model of frames 0-2399) performing
                                frames 2400-2999, cloned onto the woman target: Pearson r of
                                the target's and the performer's mouth opening
clone_other_performer_mouth_corr_grid_others  each grid_others speaker (the face build_face
                                made of the clip) performing the clip, cloned onto the woman and
                                the man (not onto themselves): mean r (the note: the worst)
enrol_switch_drops              graphs/clone_live.json --set source_model=enrol on FGNET frames
                                0-719 (30 s; quick: 0-479) replayed paced at 24 fps: frames the
                                flow limiter dropped in the first second after the switch from
                                detector to AAM tracking (the note gives the drops before)
enrol_fps                       the same graph free-running: frames per second through the whole
                                graph (fit, map, render, side by side, encode) once enrolled
"""

from __future__ import annotations

import time

import numpy as np

FIGURES = ["build_face_rtf", "face_track_error_iod_fgnet", "face_track_error_iod_fgnet_labels",
           "face_track_error_iod_grid_others", "face_track_error_iod_grid_others_labels",
           "clone_other_performer_mouth_corr", "clone_other_performer_mouth_corr_grid_others",
           "enrol_switch_drops", "enrol_fps"]
SPLIT = 2400  # FGNET: build from [0, SPLIT), measure on [SPLIT, 4800)


def _score(aam, video, labels, start=0, stop=None):
    """Track frames [start, stop) from a detection; mean IOD error at the labelled ones."""
    from facegraph.nodes.aam import track
    from facegraph.nodes.face.build import iod_error
    from facegraph.nodes.io.media import iter_video_frames
    res = track(aam, (f for _, f in iter_video_frames(video, start, stop)))
    idx = [i for i in sorted(labels) if start <= i < start + len(res["landmarks"])]
    found = res["landmarks"][[i - start for i in idx]]
    return float(iod_error(found, np.stack([labels[i] for i in idx])).mean()), res


def _labels_model(video, labels, keep):
    from facegraph.nodes.aam import build_aam
    from facegraph.nodes.io.media import iter_video_frames
    idx = [i for i in sorted(labels) if keep(i)]
    want, frames = set(idx), {}
    for i, (_, f) in enumerate(iter_video_frames(video, 0, max(idx) + 1)):
        if i in want:
            frames[i] = f
    return build_aam(np.stack([labels[i] for i in idx]), np.stack([frames[i] for i in idx]))


def _clone_corr(performer, track, target, n=None):
    """Pearson r of the target's and the performer's mouth opening over a track, cloned as
    the clone graphs do (neutral faces, missing directions appended), and as before (means,
    no appending): (r, r_before)."""
    from facegraph.nodes.retarget.mapping import Retargeting
    from facegraph.nodes.retarget.measures import mouth_opening, pearson
    ok = track["converged"][:n]
    params, mouth = track["params"][:n][ok], mouth_opening(track["landmarks"][:n][ok])
    out = []
    for r in (Retargeting(append_missing=True, source_neutral=performer.neutral,
                          target_neutral=target.neutral), Retargeting()):
        r.fit(performer.aam, target.aam)
        model = r.augment_target(target.aam)
        out.append(pearson(mouth_opening(model.landmarks(r.transform(params))), mouth))
    return tuple(out)


def run(quick=False):
    from facegraph.nodes.face import build_face, resolve_face
    from facegraph.nodes.io.corpus import read_clip_landmarks
    from facegraph.runtime.paths import data_root

    root = data_root()
    fgnet = root / "talking_face/franck.mp4"
    fg_labels = read_clip_landmarks(root / "talking_face/landmarks", image_size=None)
    out = {}

    build_stop = 750 if quick else SPLIT
    t0 = time.perf_counter()
    face = build_face(fgnet, stop=build_stop, name="fgnet")
    wall = time.perf_counter() - t0
    rec = face.report["duration_s"]
    out["build_face_rtf"] = {
        "value": round(rec / wall, 2), "unit": "x real time", "aim": ">= 1",
        "note": f"FGNET frames 0-{build_stop - 1} ({rec:.0f} s at 24 fps, 360x288): "
                f"{face.report['examined']} examined, model from "
                f"{len(face.report['frames_used'])}, rebuild kept: "
                f"{face.report['rebuild'].get('kept')}; {wall:.1f} s wall"}

    m_stop = 3000 if quick else 4800
    e_face, perf = _score(face.aam, fgnet, fg_labels, SPLIT, m_stop)
    lab_model = _labels_model(fgnet, fg_labels, lambda i: i < build_stop)
    e_lab, _ = _score(lab_model, fgnet, fg_labels, SPLIT, m_stop)
    out["face_track_error_iod_fgnet"] = {
        "value": round(e_face, 5), "unit": "IOD", "aim": "within 10% of the labels model",
        "note": f"build_face model of FGNET 0-{build_stop - 1}, tracking {SPLIT}-{m_stop - 1}, "
                f"scored at their shipped labels; ratio to the labels model "
                f"{e_face / e_lab:.3f}"}
    out["face_track_error_iod_fgnet_labels"] = {
        "value": round(e_lab, 5), "unit": "IOD", "aim": "-",
        "note": f"a model from the shipped labels of FGNET 0-{build_stop - 1}, same frames"}

    speakers = sorted(p.name for p in (root / "grid_others/landmarks").iterdir())
    if quick:
        speakers = speakers[:3]
    e_f, e_l, performers = [], [], {}
    for s in speakers:
        video = next((root / "grid_others/video").glob(f"{s}.*"))
        labels = read_clip_landmarks(root / "grid_others/landmarks" / s, image_size=None)
        f = build_face(video, exclude=tuple(labels))
        err, res = _score(f.aam, video, labels)
        e_f.append(err)
        performers[s] = (f, res)
        e_l.append(_score(_labels_model(video, labels, lambda i: True), video, labels)[0])
    out["face_track_error_iod_grid_others"] = {
        "value": round(float(np.mean(e_f)), 5), "unit": "IOD",
        "aim": "within 10% of the labels model",
        "note": f"{len(speakers)} speakers, build_face without the labelled frames; per "
                f"speaker {', '.join(f'{v:.4f}' for v in e_f)}; ratio to labels "
                f"{np.mean(e_f) / np.mean(e_l):.3f}"}
    out["face_track_error_iod_grid_others_labels"] = {
        "value": round(float(np.mean(e_l)), 5), "unit": "IOD", "aim": "-",
        "note": "models from the 5 shipped labels, scored on those same (training) frames"}

    # any performer drives any target: FGNET performing (its own built face) onto the woman
    n = 600 if not quick else 300
    corr, before = _clone_corr(face, perf, resolve_face("woman", source=face.aam), n)
    out["clone_other_performer_mouth_corr"] = {
        "value": round(corr, 4), "unit": "r", "aim": ">= 0.8",
        "note": f"FGNET frames {SPLIT}-{SPLIT + n - 1} tracked by its build_face model, cloned "
                f"onto the woman as clone_live/clone_batch do (neutral to neutral, the "
                f"directions she lacks appended): target vs performer mouth opening; "
                f"mean-to-mean without appending (before): {before:.4f}"}
    targets = {t: resolve_face(t) for t in ("woman", "man")}
    rows = {f"{s}->{t}": _clone_corr(f, res, targets[t])
            for s, (f, res) in performers.items() for t in targets
            if (s, t) not in (("brbk7n", "woman"), ("swiz3n", "man"))}  # not onto themselves
    worst = min(rows, key=lambda k: rows[k][0])
    out["clone_other_performer_mouth_corr_grid_others"] = {
        "value": round(float(np.mean([v[0] for v in rows.values()])), 4), "unit": "r",
        "aim": ">= 0.8",
        "note": f"each grid_others speaker's build_face face performing his or her clip, "
                f"cloned onto woman and man ({len(rows)} pairs), mean; worst {worst} "
                f"{rows[worst][0]:.3f}; before (mean-to-mean, no appending): mean "
                f"{np.mean([v[1] for v in rows.values()]):.3f}, worst "
                f"{min(v[1] for v in rows.values()):.3f}"}
    out.update(enrol_figures(quick))
    return out


def _enrol_run(paced, stop, tmp):
    """clone_live.json enrolling the FGNET performer: (enrolment info, drop times, stats)."""
    import io
    from facegraph.runtime import default_environment
    from facegraph.runtime.events import Events
    from facegraph.runtime.graphfile import load_graph_doc
    from facegraph.runtime.paths import project_root
    from facegraph.runtime.stream import StreamScheduler
    from facegraph.runtime.validate import build_graph
    env = default_environment()
    path = project_root() / "graphs" / "clone_live.json"
    sets = [("video", "data:talking_face/franck.mp4"), ("source_model", "enrol"),
            ("paced", paced), ("src.stop", stop), ("out", f"{tmp}/live_{paced}.mp4"),
            ("enrol_face", f"{tmp}/face_{paced}")]
    gdoc = load_graph_doc(path, sets)
    events = Events(stream=io.StringIO(), tty=False, keep=True)
    mif = int(gdoc.doc["meta"]["max_in_flight"])
    res = StreamScheduler(env, events=events, max_in_flight=mif).run(build_graph(gdoc, env))
    drops = [e["t_us"] for e in events.log if e.get("event") == "drop"]
    return res.values[("drive", "enrolment")], drops, res.stats


def enrol_figures(quick=False):
    import os
    import tempfile
    stop = 480 if quick else 720
    with tempfile.TemporaryDirectory() as tmp:
        info, drops, stats = _enrol_run(True, stop, tmp)
        free, _, _ = _enrol_run(False, 2 * stop, tmp)  # fast: the switch comes later
    load = os.getloadavg()[0]
    sw = info["switch"]
    if sw is None:
        raise RuntimeError(f"enrolment did not switch to tracking within {stop} frames: {info}")
    t = np.array(drops, float)
    after = int(((t >= sw["t_us"]) & (t < sw["t_us"] + 1e6)).sum())
    before = int((t < sw["t_us"]).sum())
    later = int((t >= sw["t_us"] + 1e6).sum())
    fs = free["switch"]
    if fs is None:
        raise RuntimeError(f"free-running enrolment did not switch within {2 * stop} frames")
    return {
        "enrol_switch_drops": {
            "value": after, "unit": "frames", "aim": "0",
            "note": f"FGNET 0-{stop - 1} paced at 24 fps, 5 s enrolment: switch at frame "
                    f"{sw['frame']} ({sw['t_us'] / 1e6:.1f} s; face built in "
                    f"{info['build_seconds']:.1f} s in a child process); drops while the "
                    f"detector drove the target {before}, after the first second of tracking "
                    f"{later}; {stats['write']['packets']} of {stop} frames written; load average "
                    f"{load:.1f} on {os.cpu_count()} cores"},
        "enrol_fps": {
            "value": round(free["tracked_frames"] / free["tracked_seconds"], 1),
            "unit": "frames/s", "aim": ">= 25",
            "note": f"the same graph free-running: {free['tracked_frames']} frames after the "
                    f"switch (frame {fs['frame'] if fs else '-'}) in "
                    f"{free['tracked_seconds']:.1f} s, whole graph (track, map, render, side "
                    f"by side, H.264); face.drive's own thread {free['tracked_cpu_ms']:.1f} CPU "
                    f"ms a frame, {free['tracked_converged']:.0%} of the tracked frames "
                    f"converged; load average {load:.1f}"},
    }


if __name__ == "__main__":  # pragma: no cover
    import json
    print(json.dumps(run(quick=True), indent=1))
