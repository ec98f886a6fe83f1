"""Lively, faithful faces: head motion, eyes, blinks, mouth articulation and resynthesis quality.

All on GRID s1's held-out clips (``split_clips``), with the sample AAM (built from training clips)
and a unit index and a motion index built from the training clips only:

- text: each held-out transcript spoken by espeak-ng, unit selection carrying the whole face
  (pose, brows, eyes, blinks) of the recordings it selects (``UnitIndex.motion_path``, seed = clip
  number), against the clip's own AAM track: head-centre and eye-opening standard
  deviation ratios, blinks per minute, mouth-opening standard deviation ratio.
- lip-sync: unit selection from the clip's own aligned phones (pocketsphinx), + motion: mouth
  opening Pearson r and standard deviation ratio against the track.
- resynthesis: each clip's fitted parameters rendered over its own frames (as
  ``graphs/resynthesize.json`` does), SSIM against the original frame over the face hull; and the
  same for faces made by ``build_face`` from frames 0-49 of each ``grid_others`` clip, scored on
  frames 50-74 (which the face never saw).

Figures are written to ``benchmarks/results/motion.json`` too.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

FIGURES = ["text_head_motion_ratio", "text_head_step_ratio", "text_motion_run_s",
           "text_eye_motion_ratio", "text_blinks_per_min", "text_blinks_per_min_validation",
           "mouth_articulation_ratio_text", "mouth_articulation_ratio_lipsync",
           "lipsync_mouth_corr", "lipsync_closure_ratio", "lipsync_silence_ratio",
           "resynth_face_ssim", "resynth_face_ssim_build_face"]
ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results" / "motion.json"


def _build_face_ssim(quick):
    """SSIM over the face hull of faces built by ``build_face`` from frames 0-49 of each
    grid_others clip, tracked and resynthesised over frames 50-74 (unseen by the face)."""
    from facegraph.nodes.aam import track
    from facegraph.nodes.aam.blend import face_ssim
    from facegraph.nodes.face import build_face
    from facegraph.nodes.io.media import read_video
    from facegraph.runtime.paths import data_root
    videos = sorted((data_root() / "grid_others" / "video").glob("*.mpg"))[:3 if quick else None]
    per = []
    for v in videos:
        face = build_face(v, stop=50)
        frames, _, _ = read_video(v)
        P = track(face.aam, frames)["params"]
        L = face.aam.landmarks(P)
        out = face.aam.render(P[50:], background=frames[50:], feather=2)
        per.append(np.mean([face_ssim(frames[50 + k], out[k], L[50 + k])
                            for k in range(len(out))]))
    return {"value": float(np.mean(per)), "unit": "SSIM", "aim": ">= 0.75",
            "note": f"{len(per)} grid_others speakers: build_face from frames 0-49, tracked and "
                    f"resynthesised over frames 50-74 (unseen), SSIM over the face hull; per "
                    f"speaker {', '.join(f'{x:.3f}' for x in per)}"}


def _stats(L):
    from facegraph.nodes.retarget.measures import mouth_opening
    from facegraph.nodes.speech import motion as M
    eye = M.eye_opening(L)
    head = M.head_centre(L)
    return {"head": float(np.linalg.norm(head.std(0))), "eye": float(eye.std()),
            "head_step": float(np.linalg.norm(np.diff(head, axis=0), axis=1).mean()),
            "blinks": M.detect_blinks(eye)[1], "mouth": mouth_opening(L), "frames": len(L)}


def _text_validation(aam, tracks, units, corpus, clips, speak, seeds=(0, 1)):
    """The text figures on training clips (the validation split choices are made on): each
    clip's transcript spoken by espeak-ng, unit selection with the clip's own instances
    excluded, against the clip's track; blinks per minute and the head ratios, over ``seeds``."""
    real = [_stats(np.asarray(tracks[c]["landmarks"])) for c in clips]
    spoken = {c: speak(corpus[c].transcript)[1] for c in clips}
    synth = []
    for s in seeds:
        for i, c in enumerate(clips):
            ex = units.clip_names_.index(c)
            path = units.motion_path(spoken[c], seed=i + 1000 * s, exclude_clip=ex)
            synth.append(_stats(aam.landmarks(units.synthesize(spoken[c], path=path)[0])))
    bpm = lambda xs: sum(x["blinks"] for x in xs) / (sum(x["frames"] for x in xs) / 1500.0)  # noqa: E731
    mean = lambda xs, k: np.mean([x[k] for x in xs])  # noqa: E731
    return {"value": float(bpm(synth)), "unit": "per min", "aim": f"~ real ({bpm(real):.1f})",
            "note": f"{len(clips)} training clips (validation: each clip's own instances "
                    f"excluded, {len(seeds)} seeds): blinks in the synthesised faces; the "
                    f"tracked speaker on the same clips {bpm(real):.1f}/min; head motion "
                    f"{mean(synth, 'head') / mean(real, 'head'):.2f}x, head step "
                    f"{mean(synth, 'head_step') / mean(real, 'head_step'):.2f}x his"}


def run(quick=False):
    from bench_text import _alignment

    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.aam.blend import face_ssim
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.io.corpus import read_grid_corpus
    from facegraph.nodes.io.media import read_audio, read_video
    from facegraph.nodes.retarget.measures import pearson
    from facegraph.nodes.speech import motion as M
    from facegraph.nodes.text.align import grid_clips
    from facegraph.nodes.text.espeak import synthesize as speak
    from facegraph.nodes.text.unitsel import build_units
    from facegraph.runtime.paths import data_root

    root = data_root() / "grid_s1"
    names = grid_clips(root)
    aam, tracks = sample_model()
    alignment, _ = _alignment(root, names)
    train, held = split_clips(names)
    held = held[:8] if quick else held
    corpus = {c.name: c for c in read_grid_corpus(root).clips}
    t = tracks
    units = build_units(aam, tracks, alignment, [c for c in train if c in alignment["clips"]])
    fit_clips = train[::4] if quick else train
    audio = {c: (read_audio(corpus[c].video, sr=16000, mono=True).mono(), 16000)
             for c in fit_clips + held}
    index = M.MotionIndex().fit({c: t[c]["params"] for c in fit_clips},
                                {c: t[c]["landmarks"] for c in fit_clips},
                                {c: audio[c] for c in fit_clips}, n_shape=aam.n_shape,
                                converged={c: t[c]["converged"] for c in fit_clips})
    proj = M.region_weights(aam)
    real, text, lips, ssim, runs = [], [], [], [], []
    closure = {"synth": [], "real": []}
    silence = {"synth": [], "real": []}
    for i, c in enumerate(held):
        L = np.asarray(t[c]["landmarks"])
        real.append(_stats(L))
        # text: espeak-ng's voice and timing
        wav, phones = speak(corpus[c].transcript)
        path = units.motion_path(phones, seed=i)
        p, _ = units.synthesize(phones, path=path)
        text.append(_stats(aam.landmarks(p)))
        first = units.runs(phones, path)
        for f in np.unique(first):   # each run's length (s): one recording in real time
            runs.append(phones["end_s"][np.flatnonzero(first == f).max()] - phones["start_s"][f])
        # lip-sync: the clip's own sound, aligned
        if c in alignment["clips"]:
            ph = alignment["clips"][c]
            p, _ = units.synthesize(ph)
            mot = index.synthesize(M.prosody(*audio[c], len(p)), seed=i)
            s = _stats(aam.landmarks(M.apply_motion(p, mot, proj, n_shape=aam.n_shape)))
            n = min(len(s["mouth"]), len(L))
            s["r"] = pearson(s["mouth"][:n], real[-1]["mouth"][:n])
            lips.append(s)
            for ph_, a, b in zip(ph["phone"], ph["start_s"], ph["end_s"]):
                f = int(round((a + b) / 2 * 25))
                if ph_ in ("P", "B", "M") and f < n:
                    closure["synth"].append(s["mouth"][f])
                    closure["real"].append(real[-1]["mouth"][f])
                fr = np.arange(int(np.ceil(a * 25)), min(int(b * 25), n))
                if ph_ == "SIL" and len(fr) > 2:
                    silence["synth"].append(s["mouth"][fr].mean())
                    silence["real"].append(real[-1]["mouth"][fr].mean())
        # resynthesis: the fitted parameters over the clip's own frames
        frames, _, _ = read_video(corpus[c].video)
        P = np.asarray(t[c]["params"])
        rendered = aam.render(P, background=frames, feather=2)
        ssim.append(np.mean([face_ssim(frames[k], rendered[k], L[k])
                             for k in range(0, len(frames), 5)]))

    def ratio(key, synth):
        return float(np.mean([s[key] for s in synth]) / np.mean([r[key] for r in real]))

    def mouth_ratio(synth):
        return float(np.mean([s["mouth"].std() for s in synth])
                     / np.mean([r["mouth"].std() for r in real]))

    minutes = lambda xs: sum(x["frames"] for x in xs) / 25.0 / 60.0  # noqa: E731
    real_bpm = sum(r["blinks"] for r in real) / minutes(real)
    n = f"{len(held)} held-out GRID s1 clips"
    figs = {
        "text_head_motion_ratio": {
            "value": ratio("head", text), "unit": "ratio", "aim": "0.5 .. 2",
            "note": f"{n}: head-centre (eye corners, nose bridge) standard deviation, espeak-ng "
                    f"text, unit selection carrying the selected recordings' whole face / the "
                    f"clip's track (real {np.mean([r['head'] for r in real]):.4f} IOD); mean "
                    f"frame-to-frame head step {ratio('head_step', text):.2f}x the real one"},
        "text_head_step_ratio": {
            "value": ratio("head_step", text), "unit": "ratio", "aim": "~ 1",
            "note": f"{n}: mean frame-to-frame head-centre step, espeak-ng text / tracked (> 1: "
                    f"a jittery head; 1.12 when each phone picked its own recording)"},
        "text_motion_run_s": {
            "value": float(np.mean(runs)), "unit": "s",
            "note": f"{n}: mean length of the runs of one recording whose whole face plays in "
                    f"real time ({len(runs)} runs; median {np.median(runs):.2f} s; "
                    f"UnitIndex.motion_path carry_cost 0.45; ~0.25 s before carrying)"},
        "text_eye_motion_ratio": {
            "value": ratio("eye", text), "unit": "ratio", "aim": ">= 0.7",
            "note": f"{n}: eyelid-gap standard deviation, synthesised / tracked"},
        "text_blinks_per_min": {
            "value": sum(s["blinks"] for s in text) / minutes(text), "unit": "per min",
            "aim": f"~ real ({real_bpm:.0f})",
            "note": f"{n}: blinks (eyelid gap < 0.6 x median) in the synthesised faces; the "
                    f"tracked speaker: {real_bpm:.1f}/min"},
        "mouth_articulation_ratio_text": {
            "value": mouth_ratio(text), "unit": "ratio", "aim": "0.85 .. 1.2",
            "note": f"{n}: inner-lip opening standard deviation, espeak-ng text / tracked"},
        "mouth_articulation_ratio_lipsync": {
            "value": mouth_ratio(lips), "unit": "ratio", "aim": "0.85 .. 1.2",
            "note": f"{len(lips)} clips: lip-sync from the clip's aligned phones / tracked"},
        "lipsync_mouth_corr": {
            "value": float(np.mean([s["r"] for s in lips])), "unit": "r", "aim": ">= 0.88",
            "note": f"{len(lips)} clips: lip-sync mouth opening vs tracked, Pearson, mean"},
        "lipsync_closure_ratio": {
            "value": float(np.mean(closure["synth"]) / np.mean(closure["real"])), "unit": "ratio",
            "aim": "<= 1.2",
            "note": f"mouth opening at the centre of {len(closure['real'])} /p b m/, lip-sync "
                    "/ tracked (1: closes as much as the speaker)"},
        "lipsync_silence_ratio": {
            "value": float(np.mean(silence["synth"]) / np.mean(silence["real"])),
            "unit": "ratio", "aim": "<= 1.2",
            "note": f"mean mouth opening over {len(silence['real'])} silences (SIL, > 2 frames), "
                    "lip-sync / tracked (<= 1: the mouth rests as the speaker's does)"},
        "resynth_face_ssim": {
            "value": float(np.mean(ssim)), "unit": "SSIM", "aim": ">= 0.75 (tests: >= 0.7)",
            "note": f"{n}: the sample AAM's fit rendered over the clip (feather 2), grey SSIM "
                    f"over the face hull, every 5th frame; worst clip {np.min(ssim):.3f}"},
    }
    val = [c for c in train if c in units.clip_names_]
    figs["text_blinks_per_min_validation"] = _text_validation(
        aam, t, units, corpus, val[::4] if quick else val, speak)
    figs["resynth_face_ssim_build_face"] = _build_face_ssim(quick)
    if not quick:
        tmp = RESULTS.with_suffix(".tmp")
        tmp.write_text(json.dumps(figs, indent=1))
        os.replace(tmp, RESULTS)
    return figs


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    for k, v in run(quick="--quick" in sys.argv).items():
        print(k, v)
