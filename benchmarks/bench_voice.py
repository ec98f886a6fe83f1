#!/usr/bin/env python3
"""Voice maps on held-out GRID s1 clips and on voices they never heard (issue 14).

    python benchmarks/run.py voice [--quick]       # the figures below
    python benchmarks/bench_voice.py --study       # what was tried: table in benchmarks/results

Both maps (the network and the CCA-linear map) are trained as their nodes train them in
``graphs/voice_to_face.json`` (``speech.train_network`` with the phones recognised in the training
clips, ``text.recognise_corpus``; ``speech.train_linear``) on the training clips of
``split_clips``; the network reads the phones recognised in each clip it maps (pocketsphinx's
phone loop, as ``text.align`` without a transcript), every recognition cached.
The mouth opening is the inner-lip gap (iBUG points 62-66) of the predicted AAM shape, against
the real one: the AAM track for GRID s1's 30 held-out clips; for the ten ``grid_others``
speakers (six men, four women, one clip each), their own mouth on every frame, measured twice
(the shipped labels only cover 5 frames per clip): tracked by the speaker's own face-folder AAM
(``build_face`` on the clip, then its AAM tracks every frame: the headline figures, sub-pixel
like GRID s1's reference) and found by dlib's 68-point predictor (the annotator of the shipped
labels; integer pixels, so a 1-2 px mouth is coarsely quantised: the ``_dlib`` figures); both
cached under the cache folder.

Figures
-------
voice_mouth_corr                    network: per-clip Pearson r of the mouth opening, held out
voice_val_mouth_corr                the same on the network's validation clips (training clips
                                    held back for early stopping): variants are chosen on it
voice_linear_mouth_corr             the same for the linear map
mouth_articulation_ratio_voice      network: predicted / real std of the mouth opening per clip
mouth_articulation_ratio_voice_linear
voice_other_speakers_mouth_corr     network: mean over the ten grid_others speakers of r
                                    against the speaker's own mouth (own-face AAM track;
                                    aim >= 0.75)
voice_other_speakers_mouth_corr_min the worst of the ten (aim >= 0.6)
voice_other_speakers_mouth_corr_dlib, voice_other_speakers_mouth_corr_dlib_min
                                    the same against dlib's per-frame landmarks
voice_linear_other_speakers_mouth_corr, voice_linear_other_speakers_mouth_corr_dlib
voice_silence_rest                  network: mouth opening in 1 s of digital silence appended to
                                    held-out clips minus the real opening in the clip's own
                                    trailing silence, in standard deviations of the real opening
                                    (0 = rests like the speaker)
voice_linear_silence_rest           the same for the linear map
voice_closure_open                  network: at the onsets of GRID's words that start with /p b/
                                    (bin, blue, by, place, please, the letters b and p; from the
                                    .align word timings), the least predicted opening within +-2
                                    frames minus the least real one, in real standard deviations
                                    (0 = closes as far as the speaker)
voice_linear_closure_open           the same for the linear map
voice_other_speakers_mouth_corr_no_vtln, voice_val_mouth_corr_no_vtln
                                    the same figures with the recordings' MFCCs unwarped
voice_vtln_warps                    the median warp test-time VTLN chose for the grid_others
                                    recordings (each one's in the note)
voice_train_s                       training the default network (with its warped copies)

Both maps read each recording's MFCCs at the vocal-tract-length warp ``speech.vtln_warp``
chooses for it (maximum likelihood under ``speech.train_vtln``'s model of the training clips,
:mod:`facegraph.nodes.speech.vtln`), as voice_to_face does.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from typing import NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

FIGURES = ["voice_mouth_corr", "voice_val_mouth_corr", "voice_linear_mouth_corr", "mouth_articulation_ratio_voice",
           "mouth_articulation_ratio_voice_linear", "voice_other_speakers_mouth_corr",
           "voice_other_speakers_mouth_corr_min", "voice_other_speakers_mouth_corr_dlib",
           "voice_other_speakers_mouth_corr_dlib_min", "voice_linear_other_speakers_mouth_corr",
           "voice_linear_other_speakers_mouth_corr_dlib",
           "voice_silence_rest", "voice_linear_silence_rest", "voice_closure_open",
           "voice_linear_closure_open", "voice_other_speakers_mouth_corr_no_vtln",
           "voice_val_mouth_corr_no_vtln", "voice_vtln_warps", "voice_train_s"]

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
UPPER_LIP, LOWER_LIP = 62, 66
# the four women of grid_others (median F0 170-201 Hz; the six men 86-127 Hz, GRID s1 93-105)
WOMEN = ("brbk7n", "lbbc2a", "lrwp9a", "lwbsza")
SR, FPS = 16000, 25.0


# ------------------------------------------------------------------------------------------
# data
# ------------------------------------------------------------------------------------------
class Other(NamedTuple):
    """One grid_others clip: its audio's inputs and the speaker's own mouth opening."""
    features: np.ndarray
    phones: object
    dlib: np.ndarray
    face: np.ndarray


def opening(landmarks):
    """Inner-lip gap (T,) in pixels of landmarks (T, 68, 2)."""
    lm = np.asarray(landmarks, dtype=np.float64)
    return np.linalg.norm(lm[:, LOWER_LIP] - lm[:, UPPER_LIP], axis=1)


def recognised(paths):
    """``{name: PhoneTrack}`` recognised from each recording alone (``paths``: name -> media
    file), each kept in the cache's memo."""
    from facegraph.nodes.io.media import read_audio
    from facegraph.nodes.text.align import PhoneRecogniser
    from facegraph.runtime.cache import memo, path_digest
    rec = PhoneRecogniser()

    def one(name, path):
        w = read_audio(path)
        return rec.recognise(w.mono(), w.sr, name)

    return {n: memo({"what": "bench_voice.phones", "v": 1, "file": path_digest(p)},
                    lambda n=n, p=p: one(n, p)) for n, p in paths.items()}


def own_face_mouth(video):
    """The mouth opening (T,) of every frame of ``video`` as the speaker's own face tracks it:
    ``build_face`` on the recording (dlib on a spread of frames, the person's own AAM), then
    the AAM tracks every frame (face.json's ``face_track_error_iod_grid_others``: 0.009 IOD
    from dlib's landmarks). A model of one face moves only as that face can, so dlib's
    frame-to-frame jitter (large against a small mouth) is not in it. Cached (a few s)."""
    from facegraph.nodes.aam import track
    from facegraph.nodes.face import build_face
    from facegraph.nodes.io.media import read_video
    from facegraph.runtime.cache import memo, path_digest

    def compute():
        face = build_face(video)
        res = track(face.aam, read_video(str(video))[0])
        lm = np.asarray(res["landmarks"], np.float64)
        lm[~np.asarray(res["converged"], bool)] = np.nan
        return lm

    key = {"what": "bench_voice.own_face_track", "v": 1, "file": path_digest(video)}
    return opening(np.asarray(memo(key, compute)))


def other_speakers():
    """``{clip: Other}`` for the ten grid_others clips: MFCC features (T, 13), the recognised
    PhoneTrack and the speaker's own mouth opening (T,) twice: ``dlib``, landmarks on every
    frame by dlib (HOG face detector + the 68-point predictor of ``face-recognition-models``,
    the annotator of the shipped labels), and ``face``, tracked by the speaker's own
    face-folder AAM (:func:`own_face_mouth`); both kept in the cache's memo."""
    import dlib
    import face_recognition_models

    from facegraph.nodes.audio.features import clip_features
    from facegraph.nodes.io.media import read_video
    from facegraph.runtime.cache import memo, path_digest
    from facegraph.runtime.paths import data_root

    def detect(video):
        nonlocal detector, predictor
        if detector is None:
            detector = dlib.get_frontal_face_detector()
            predictor = dlib.shape_predictor(
                face_recognition_models.pose_predictor_model_location())
        frames = read_video(str(video))[0]
        lm = np.full((len(frames), 68, 2), np.nan)
        for t, frame in enumerate(frames):
            boxes = detector(np.ascontiguousarray(frame), 0)
            if boxes:
                s = predictor(frame, max(boxes, key=lambda b: b.area()))
                lm[t] = [(s.part(i).x, s.part(i).y) for i in range(68)]
        return lm

    detector = predictor = None
    out = {}
    videos = sorted((data_root() / "grid_others" / "video").glob("*.mpg"))
    phones = recognised({v.stem: v for v in videos})
    for video in videos:
        key = {"what": "bench_voice.dlib68", "v": 1, "file": path_digest(video)}
        lm = np.asarray(memo(key, lambda: detect(video)))
        feats = clip_features(video, "mfcc", n_frames=len(lm))
        out[video.stem] = Other(feats, phones[video.stem], opening(lm), own_face_mouth(video))
    return out


def load_sample():
    """``(aam, tracks, corpus, train, held, feats, phones)``: GRID s1's sample model, its
    tracks, MFCCs and recognised phones of the training and held-out clips (all cached)."""
    from bench_speech import load_sample as speech_sample
    aam, tracks, feats, train, held, corpus = speech_sample()
    by_name = {c.name: c.video for c in corpus.clips}
    phones = recognised({c: by_name[c] for c in train + held})
    return aam, tracks, corpus, train, held, feats, phones


def voice_graph_params():
    """The network's parameters in ``graphs/voice_to_face.json`` (what its train node gets)."""
    params = json.loads((ROOT / "graphs" / "voice_to_face.json").read_text())["params"]
    return {k: params[k] for k in ("hidden", "context", "members")}


def vtln_inputs(est, videos, n_frames, feats=None):
    """``({name: MFCCs}, {name: warp})`` of recordings as voice_to_face reads them: each at the
    warp the VTLN model ``est`` (``speech.train_vtln``'s) chooses from the recording alone
    (``speech.vtln_warp``; ``videos``: name -> media file, ``n_frames``: name -> rows;
    ``feats``: the unwarped features where already computed)."""
    from facegraph.nodes.audio.features import clip_features, to_mono
    from facegraph.nodes.io.media import read_audio
    from facegraph.nodes.speech.vtln import recording_warp
    out, warps = {}, {}
    for name, path in videos.items():
        w, _ = recording_warp(est, to_mono(read_audio(path), SR), SR, fps=FPS)
        warps[name] = w
        out[name] = (np.asarray(feats[name]) if w == 1.0 and feats and name in feats else
                     clip_features(path, "mfcc", n_frames=n_frames[name], warp=w))
    return out, warps


def vtln_others(others, est):
    """``(others, {clip: warp})``: the grid_others clips with their features at the warp the
    VTLN model ``est`` chooses for each (:func:`vtln_inputs`)."""
    from facegraph.runtime.paths import data_root
    base = data_root() / "grid_others" / "video"
    f, w = vtln_inputs(est, {c: base / f"{c}.mpg" for c in others},
                       {c: len(o.features) for c, o in others.items()})
    return {c: o._replace(features=f[c]) for c, o in others.items()}, w


def train_default_network(corpus, tracks, aam, clips, feats, phones=None, **params):
    """The network as voice_to_face's ``speech.train_network`` trains it (its parameters in
    the graph, warped copies included; reading the recognised ``phones`` when given);
    ``params`` override."""
    from facegraph.nodes.speech.common import warped_features
    from facegraph.nodes.speech.network import train_voice_network
    from facegraph.nodes.speech.nodes_network import DEFAULT_WARPS
    from facegraph.runtime.paths import cache_root
    warps = params.pop("warps", DEFAULT_WARPS)
    aug = warped_features(corpus, "mfcc", warps, clips=clips,
                          n_frames={c: len(tracks[c]["params"]) for c in clips},
                          cache_dir=cache_root())
    params = dict(voice_graph_params(), **params)
    return train_voice_network(feats, tracks, clips, aam=aam, feature="mfcc",
                               feature_options={}, augmented=aug, phones=phones, **params)


def train_default_linear(tracks, aam, clips, feats):
    from bench_speech import train_linear
    return train_linear(feats, tracks, clips, aam)


# ------------------------------------------------------------------------------------------
# measures
# ------------------------------------------------------------------------------------------
def _predict(model):
    return getattr(model, "predict_clip", None) or model.predict


def predicted_opening(model, features, aam, phones=None):
    """The mouth opening ``model`` predicts from ``features`` (and, for a network trained with
    them, the recording's recognised ``phones``)."""
    from facegraph.nodes.speech.common import full_params
    from facegraph.nodes.speech.network import network_inputs, uses_phones
    if uses_phones(model):
        features = network_inputs(model, features, phones)
    return opening(aam.landmarks(full_params(_predict(model)(features), aam.default_similarity)))


def _r(a, b):
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


def heldout_mouth(model, aam, tracks, feats, clips, phones=None):
    """Mean per-clip r and std ratio of the mouth opening on held-out GRID s1 clips."""
    rs, arts = [], []
    for c in clips:
        p = predicted_opening(model, feats[c], aam, (phones or {}).get(c))
        r = opening(tracks[c]["landmarks"])
        rs.append(_r(p, r))
        arts.append(p.std() / max(r.std(), 1e-9))
    return float(np.mean(rs)), float(np.mean(arts))


def others_mouth(model, aam, others, reference="dlib"):
    """``{clip: r}`` against each grid_others speaker's own mouth (``reference``: "dlib" or
    "face", see :func:`other_speakers`)."""
    return {c: _r(predicted_opening(model, o.features, aam, o.phones), getattr(o, reference))
            for c, o in others.items()}


def silence_rest(model, aam, tracks, corpus, clips, seconds=1.0, warps=None):
    """Mean over clips of (predicted opening in ``seconds`` of digital silence appended to the
    clip) minus (the real opening over the clip's last 5 frames, its trailing silence), in
    standard deviations of the clip's real opening (``warps``: clip -> the MFCC warp)."""
    from facegraph.nodes.audio.features import frame_audio, frame_features, to_mono
    from facegraph.nodes.io.media import read_audio
    from facegraph.nodes.speech.network import uses_phones
    from facegraph.nodes.text.align import PhoneRecogniser
    by_name = {c.name: c for c in corpus.clips}
    out = []
    for c in clips:
        y = to_mono(read_audio(by_name[c].video), SR)
        T = len(tracks[c]["params"])
        n_sil = int(seconds * FPS)
        y = np.concatenate([y, np.zeros(int(seconds * SR) + SR // 10, np.float32)])
        f = frame_features(frame_audio(y, SR, fps=FPS, n_frames=T + n_sil), "mfcc", sr=SR,
                           warp=(warps or {}).get(c, 1.0))
        ph = PhoneRecogniser().recognise(y, SR, c) if uses_phones(model) else None
        p = predicted_opening(model, f, aam, ph)
        real = opening(tracks[c]["landmarks"])
        out.append((p[T + 6:].mean() - real[-5:].mean()) / max(real.std(), 1e-9))
    return float(np.mean(out))


BILABIAL_WORDS = ("bin", "blue", "by", "place", "please", "b", "p")


def closure_open(model, aam, tracks, feats, corpus, clips, phones=None):
    """Mean over bilabial word onsets of (least predicted opening within +-2 frames of the
    onset) minus (least real opening there), in the clip's real opening standard deviations."""
    from facegraph.nodes.io.corpus import read_align
    by_name = {c.name: c for c in corpus.clips}
    out = []
    for c in clips:
        if not by_name[c].align:
            continue
        p = predicted_opening(model, feats[c], aam, (phones or {}).get(c))
        r = opening(tracks[c]["landmarks"])
        for w in read_align(by_name[c].align):
            if w.word in BILABIAL_WORDS:
                t = int(round(w.start_s * FPS))
                sl = slice(max(t - 2, 0), min(t + 3, len(r)))
                out.append((p[sl].min() - r[sl].min()) / max(r.std(), 1e-9))
    return float(np.mean(out)), len(out)


# ------------------------------------------------------------------------------------------
# figures
# ------------------------------------------------------------------------------------------
REFERENCES = {"face": "each speaker's own face-folder AAM track (build_face), every frame",
              "dlib": "dlib's 68 points on every frame"}


def _others_figures(tag, model, aam, others):
    """The grid_others figures of one map: the headline against the speakers' own-face AAM
    tracks (sub-pixel, like the AAM tracks GRID s1's held-out clips are scored against),
    the same against dlib's per-frame landmarks (``_dlib``)."""
    out = {}
    for ref, suffix in (("face", ""), ("dlib", "_dlib")):
        o = others_mouth(model, aam, others, ref)
        worst = min(o, key=o.get)
        head = not tag and not suffix
        out[f"voice{tag}_other_speakers_mouth_corr{suffix}"] = {
            "value": float(np.mean(list(o.values()))), "unit": "r",
            "aim": ">= 0.75" if head else "report",
            "note": f"10 grid_others speakers vs their own mouth ({REFERENCES[ref]}): "
                    + ", ".join(f"{c} {v:.2f}" for c, v in o.items())}
        if not tag:
            out[f"voice_other_speakers_mouth_corr{suffix}_min"] = {
                "value": o[worst], "unit": "r", "aim": ">= 0.6" if head else "report",
                "note": f"worst: {worst} ({ref})"}
    return out


def run(quick=False):
    from facegraph.nodes.speech.nodes_network import DEFAULT_WARPS
    from facegraph.nodes.speech.vtln import WarpEstimator
    aam, tracks, corpus, train, held, feats, phones = load_sample()
    clips = train[:90] if quick else train
    others = other_speakers()
    t0, c0 = time.perf_counter(), time.process_time()
    net = train_default_network(corpus, tracks, aam, clips, feats, phones)
    train_s, train_cpu = time.perf_counter() - t0, time.process_time() - c0
    lin = train_default_linear(tracks, aam, clips, feats)
    val = validation_clips(net, clips, DEFAULT_WARPS)
    # test-time VTLN as voice_to_face's speech.train_vtln / speech.vtln_warp do it: both maps
    # read the MFCCs of every recording they map at its own warp (training is unchanged)
    t1 = time.perf_counter()
    est = WarpEstimator().fit([feats[c] for c in clips])
    vtln_s = time.perf_counter() - t1
    by_name = {c.name: c.video for c in corpus.clips}
    s1 = sorted(set(held) | set(val))
    vfeats, vwarps = vtln_inputs(est, {c: by_name[c] for c in s1},
                                 {c: len(tracks[c]["params"]) for c in s1}, feats)
    plain = others
    others, owarps = vtln_others(others, est)
    where = f"{len(held)} held-out GRID s1 clips, trained on {len(clips)}"
    out = {}
    for tag, model in (("", net), ("_linear", lin)):
        r, art = heldout_mouth(model, aam, tracks, vfeats, held, phones)
        sil = silence_rest(model, aam, tracks, corpus, held[:10], warps=vwarps)
        out[f"voice{tag}_mouth_corr"] = {
            "value": r, "unit": "r", "aim": ">= 0.85" if not tag else "report",
            "note": f"inner-lip gap vs tracked, per clip; {where}"}
        out[f"mouth_articulation_ratio_voice{tag}"] = {
            "value": art, "unit": "ratio", "aim": "0.85..1.2",
            "note": f"predicted / real std of the inner-lip gap per clip; {where}"}
        out.update(_others_figures(tag, model, aam, others))
        closure, n_onsets = closure_open(model, aam, tracks, vfeats, corpus, held, phones)
        out[f"voice{tag}_closure_open"] = {
            "value": closure, "unit": "sd", "aim": "<= 0.3",
            "note": f"{n_onsets} /p b/ word onsets in the held-out clips"}
        out[f"voice{tag}_silence_rest"] = {
            "value": sil, "unit": "sd", "aim": "|x| <= 0.3",
            "note": "opening in 1 s of appended digital silence minus the real trailing-"
                    "silence opening, 10 held-out clips"}
    # the same without VTLN (what test-time VTLN changes), and the warps it chose
    o0, o1 = others_mouth(net, aam, plain, "face"), others_mouth(net, aam, others, "face")

    def women(o, are=True):
        return float(np.mean([v for c, v in o.items() if (c in WOMEN) == are]))

    out["voice_other_speakers_mouth_corr_no_vtln"] = {
        "value": float(np.mean(list(o0.values()))), "unit": "r",
        "note": f"the network's figure with every recording's MFCCs unwarped (worst "
                f"{min(o0.values()):.3f}; the four women {women(o0):.3f}, with VTLN "
                f"{women(o1):.3f}; the six men {women(o0, False):.3f}, with VTLN "
                f"{women(o1, False):.3f})"}
    out["voice_vtln_warps"] = {
        "value": float(np.median(list(owarps.values()))), "unit": "warp",
        "note": "median warp chosen for the grid_others recordings: "
                + ", ".join(f"{c} {w:.2f}" for c, w in owarps.items())
                + f"; GRID s1 held out {min(vwarps[c] for c in held):.2f}.."
                  f"{max(vwarps[c] for c in held):.2f} (median "
                  f"{np.median([vwarps[c] for c in held]):.2f}); model fit {vtln_s:.1f} s"}
    out["voice_val_mouth_corr_no_vtln"] = {
        "value": heldout_mouth(net, aam, tracks, feats, val, phones)[0], "unit": "r",
        "note": "the validation figure with the MFCCs unwarped"}
    g = voice_graph_params()
    out["voice_val_mouth_corr"] = {
        "value": heldout_mouth(net, aam, tracks, vfeats, val, phones)[0], "unit": "r",
        "note": f"the network on its {len(val)} validation clips (training clips held back for "
                f"early stopping and the articulation gain, never fitted): where variants "
                f"are compared (--study), before the held-out clips"}
    out["voice_train_s"] = {
        "value": train_s, "unit": "s",
        "note": f"wall; {train_cpu:.0f} CPU s (one BLAS thread); MFCC + recognised phone classes, "
                f"H={g['hidden']}, context {g['context']}, {g['members']} members averaged, "
                f"warps {list(DEFAULT_WARPS)}, {net.n_iter_} L-BFGS iterations in all, "
                f"{len(clips)} clips x {len(DEFAULT_WARPS)} copies"}
    return out


# ------------------------------------------------------------------------------------------
# the study: which speaker-independent inputs, measured
# ------------------------------------------------------------------------------------------
WARPS = (0.85, 0.9, 1.0, 1.1, 1.2)
# what a row's parameters override (fixed here, not the graph's: a row means the same network
# whatever voice_to_face now uses)
STUDY_BASE = {"hidden": 20, "context": 6, "members": 1}
PH = {"hidden": 20}
STUDY = [  # (label, network parameters, warps, with recognised phone classes)
    ("MFCC, recordings only, H=10 (the issue-7 network)", {"hidden": 10}, (1.0,), False),
    ("MFCC, recordings only, H=20", {"hidden": 20}, (1.0,), False),
    ("MFCC, warps 0.9..1.2, H=10", {"hidden": 10}, (0.9, 1.0, 1.1, 1.2), False),
    ("MFCC, warps 0.85..1.2, H=20 (the MFCC-only default)", {"hidden": 20}, WARPS, False),
    ("MFCC, warps 0.85..1.2, H=30", {"hidden": 30}, WARPS, False),
    ("MFCC + phone classes, recordings only, H=20", {"hidden": 20}, (1.0,), True),
    ("MFCC + phone classes, warps 0.85..1.2, H=20, context 6 (voice_to_face before)", PH,
     WARPS, True),
    ("MFCC + phone classes, warps 0.85..1.2, H=30", {"hidden": 30}, WARPS, True),
    ("MFCC + phone classes, warps, H=20, context 6, seed 1", dict(PH, random_state=1), WARPS,
     True),
    ("MFCC + phone classes, warps, H=20, context 6, seed 2", dict(PH, random_state=2), WARPS,
     True),
    ("MFCC + phone classes, warps, H=20, 3 members averaged", dict(PH, members=3), WARPS, True),
    ("MFCC + phone classes, warps, H=20, 5 members averaged", dict(PH, members=5), WARPS, True),
    ("MFCC + phone classes, warps, H=20, outputs scaled by block (shape / appearance)",
     dict(PH, output_scaling="block"), WARPS, True),
    ("MFCC + phone classes, warps, H=20, with the linear skip layer", dict(PH, skip=True),
     WARPS, True),
    ("MFCC + phone classes, warps, H=20, weaker L2 (alpha 30)", dict(PH, alpha=30.0), WARPS,
     True),
    ("MFCC + phone classes, warps, H=20, context 9 frames each side", dict(PH, context=9),
     WARPS, True),
    ("MFCC + phone classes, warps, H=20, context 12 frames each side", dict(PH, context=12),
     WARPS, True),
    ("MFCC + phone classes, warps, H=20, context 9, 3 members averaged",
     dict(PH, context=9, members=3), WARPS, True),
    ("MFCC + phone classes, warps, H=20, context 9, 5 members averaged",
     dict(PH, context=9, members=5), WARPS, True),
    ("MFCC + phone classes, warps, H=30, context 9, 3 members averaged",
     dict(PH, hidden=30, context=9, members=3), WARPS, True),
    ("MFCC + phone classes, warps, H=20, context 10, 3 members averaged",
     dict(PH, context=10, members=3), WARPS, True),
    ("the same (context 10, 3 members), seed 1", dict(PH, context=10, members=3, random_state=1),
     WARPS, True),
    # chosen on the validation clips (validation_clips), not on the held-out ones
    ("context 10, 3 members, H=30", dict(PH, hidden=30, context=10, members=3), WARPS, True),
    ("context 10, 5 members", dict(PH, context=10, members=5), WARPS, True),
    ("context 8, 3 members", dict(PH, context=8, members=3), WARPS, True),
    ("context 10, 3 members, warps 0.8..1.25", dict(PH, context=10, members=3),
     (0.8, 0.9, 1.0, 1.1, 1.25), True),
    ("context 10, 3 members, warps 0.8..1.3 (6 copies)", dict(PH, context=10, members=3),
     (0.8, 0.9, 1.0, 1.1, 1.2, 1.3), True),
    ("context 10, 3 members, alpha 200", dict(PH, context=10, members=3, alpha=200.0), WARPS,
     True),
]


def validation_clips(net, train, warps):
    """The training clips ``net`` held back for early stopping (and its articulation gain):
    whole recordings (with their warped copies) its weights were not fitted to, where
    variants are compared before the held-out clips are looked at. The network's inputs are
    ordered clip by clip, the original then each warped copy (``_training_clips``)."""
    n_sets = 1 + sum(float(w) != 1.0 for w in warps)
    return sorted({train[i // n_sets] for i in net.val_clips_})


def study_network(corpus, tracks, aam, train, feats, phones, params, warps, refresh=False):
    """A study row's network (``params`` over :data:`STUDY_BASE`), trained once and kept in
    the cache's memo (``(net, train_s)``)."""
    from facegraph.nodes.speech.network import VoiceNetwork
    from facegraph.runtime.cache import memo
    key = {"what": "bench_voice.study_net", "v": 1, "params": params, "warps": list(warps),
           "phones": phones is not None, "clips": train}

    def fit():
        t0 = time.perf_counter()
        net = train_default_network(corpus, tracks, aam, train, feats, phones, warps=warps,
                                    **dict(STUDY_BASE, **params))
        net.meta["study_train_s"] = time.perf_counter() - t0
        return net

    net = memo(key, fit, save=lambda m, f: m.save(f), load=VoiceNetwork.load, refresh=refresh)
    return net, net.meta["study_train_s"]


def _fmt(v):
    return "—" if v is None else f"{v:.3f}"


def study(rows=None):
    """The study table (``rows``: indices into :data:`STUDY`, default all), merged into
    ``benchmarks/results/voice_study.{json,md}``; trained networks are cached, so a table
    re-runs in minutes."""
    aam, tracks, corpus, train, held, feats, phones = load_sample()
    others = other_speakers()
    out = []
    for i in (range(len(STUDY)) if rows is None else rows):
        label, params, warps, with_phones = STUDY[i]
        net, s = study_network(corpus, tracks, aam, train, feats,
                               phones if with_phones else None, params, warps)
        r, art = heldout_mouth(net, aam, tracks, feats, held, phones)
        val_r, _ = heldout_mouth(net, aam, tracks, feats, validation_clips(net, train, warps),
                                 phones)
        gain = net.gain_.copy()
        net.gain_[:] = 1
        _, raw = heldout_mouth(net, aam, tracks, feats, held, phones)
        net.gain_ = gain
        row = {"variant": label, "val_r": val_r, "heldout_r": r, "articulation": art,
               "articulation_raw": raw, "train_s": s}
        for ref in ("dlib", "face"):
            o = others_mouth(net, aam, others, ref)
            row[f"others_{ref}_mean"] = float(np.mean(list(o.values())))
            row[f"others_{ref}_min"] = float(min(o.values()))
        out.append(row)
        print(row, flush=True)
    # rows measured by this code, merged by label (a run of some rows keeps the others)
    store = RESULTS / "voice_study.json"
    done = json.loads(store.read_text()) if store.exists() else {}
    done.update({w["variant"]: w for w in out})
    order = [label for label, *_ in STUDY if label in done]
    RESULTS.mkdir(parents=True, exist_ok=True)
    store.write_text(json.dumps({k: done[k] for k in order}, indent=1))
    lines = ["| variant | validation r | held-out r | articulation (no gain) | others mean / min "
             "(own-face AAM) | others mean / min (dlib) | train s |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {w['variant']} | {_fmt(w.get('val_r'))} | {w['heldout_r']:.3f} "
              f"| {w['articulation']:.2f} "
              f"({w['articulation_raw']:.2f}) | {w['others_face_mean']:.3f} / "
              f"{w['others_face_min']:.3f} | {w['others_dlib_mean']:.3f} / "
              f"{w['others_dlib_min']:.3f} | {w['train_s']:.0f} |"
              for w in (done[k] for k in order)]
    (RESULTS / "voice_study.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return out


VTLN_WARPS = tuple(np.round(np.arange(0.80, 1.251, 0.05), 2))


def vtln_study(components=(8, 32)):
    """Test-time VTLN, measured (not used by voice_to_face: it lost): each recording's warp
    chosen from :data:`VTLN_WARPS` by the maximum mean log-likelihood of its warped MFCCs 1-12
    (frames louder than the training corpus's 30% energy quantile) under a diagonal GMM of the
    training clips' MFCCs (the classic VTLN estimate), then the network of STUDY row 6 maps
    the warped features. Prints r per speaker and the means, against both references."""
    from sklearn.mixture import GaussianMixture

    from facegraph.nodes.audio.features import clip_features
    from facegraph.runtime.cache import memo, path_digest
    from facegraph.runtime.paths import data_root
    aam, tracks, corpus, train, held, feats, phones = load_sample()
    others = other_speakers()
    _, params, warps, _ = STUDY[6]
    net, _ = study_network(corpus, tracks, aam, train, feats, phones, params, warps)
    X = np.concatenate([feats[c] for c in train]).astype(np.float64)
    floor = np.quantile(X[:, 0], 0.3)
    videos = {c.name: c.video for c in corpus.clips}
    videos.update({v.stem: v for v in (data_root() / "grid_others" / "video").glob("*.mpg")})

    def warped(name, T):
        return {w: memo({"what": "bench_voice.vtln_features", "v": 1, "T": T, "warp": w,
                         "file": path_digest(videos[name])},
                        lambda w=w: clip_features(videos[name], "mfcc", n_frames=T, warp=w))
                for w in VTLN_WARPS}

    def score(gmm, fw):
        def ll(f):
            f = np.asarray(f, np.float64)
            loud = f[f[:, 0] > floor][:, 1:13]
            return gmm.score(loud) if len(loud) > 10 else -np.inf
        return max(fw, key=lambda w: ll(fw[w]))

    for k in components:
        gmm = GaussianMixture(k, covariance_type="diag", random_state=0, max_iter=200).fit(
            X[X[:, 0] > floor][:, 1:13])
        rows = {"face": [], "dlib": []}
        for c, o in others.items():
            fw = warped(c, len(o.features))
            w = score(gmm, fw)
            p = predicted_opening(net, np.asarray(fw[w]), aam, o.phones)
            p1 = predicted_opening(net, o.features, aam, o.phones)
            for ref in rows:
                rows[ref].append((_r(p, getattr(o, ref)), _r(p1, getattr(o, ref))))
            print(f"  {k} components: {c} warp {w:.2f}: r (own-face AAM) {rows['face'][-1][0]:.3f}"
                  f" (unwarped {rows['face'][-1][1]:.3f})", flush=True)
        held_r = []
        for c in held:
            fw = warped(c, len(tracks[c]["params"]))
            p = predicted_opening(net, np.asarray(fw[score(gmm, fw)]), aam, phones[c])
            held_r.append(_r(p, opening(tracks[c]["landmarks"])))
        print(f"{k} components: held-out r {np.mean(held_r):.3f}; " + "; ".join(
            f"others ({ref}) mean {np.mean([a for a, _ in v]):.3f} min "
            f"{min(a for a, _ in v):.3f} (unwarped {np.mean([b for _, b in v]):.3f} / "
            f"{min(b for _, b in v):.3f})" for ref, v in rows.items()), flush=True)


def _speech_span(track, fps=FPS):
    """``(first, last + 1)`` video frames of a PhoneTrack's speech (its first and last phone
    that is not a pause)."""
    sp = [(a, b) for p, a, b in zip(track["phone"], track["start_s"], track["end_s"])
          if p not in ("SIL", "SP")]
    return int(sp[0][0] * fps), int(np.ceil(sp[-1][1] * fps))


def lagged_r(p, ref, max_lag=3):
    """``{lag: r}`` of ``p[t + lag]`` against ``ref[t]`` (lag > 0: the prediction shows a
    frame late what the reference shows now), lags ``-max_lag .. max_lag`` video frames."""
    n = min(len(p), len(ref))
    p, ref = np.asarray(p[:n]), np.asarray(ref[:n])
    return {lag: _r(p[max(lag, 0):n + min(lag, 0)], ref[max(-lag, 0):n - max(lag, 0)])
            for lag in range(-max_lag, max_lag + 1)}


def ceiling():
    """What any s1-trained predictor can reach on the grid_others clips, and what limits it.

    Per speaker, r of the mouth opening against the speaker's own mouth (own-face AAM track,
    ``face``; dlib, ``dlib``) of: unit selection over GRID s1's training clips (lip-sync's path,
    ``text.unit_select`` defaults) from (a) the clip's true transcript (its name spells it)
    forced-aligned on its own audio, ``transcript_*``, (b) the phones recognised from the audio
    alone, ``recognised_*``; (c) voice_to_face's network, ``network_*``. Then where the loss
    is: r over the speech only (first to last phone of the forced alignment, ``*_speech_r``)
    and the rest posture, the mean opening in the clip's pauses minus that in its speech in
    the clip's own sd (``rest_ref_sd`` for the speaker, ``rest_net_sd`` for the network: GRID
    s1's habit); the network's best lag (:func:`lagged_r`, an audio-video offset of the
    recording would show here) and its r there. Checks of the reference: the own-face track's and dlib's gap at the 5 shipped
    labelled frames minus the labels' gap, mean absolute px. The same rest and speech-only
    measures on GRID s1's held-out clips, and the network blended with unit selection from
    the recognised phones (a weight per row; validation clips to choose it on). Writes
    ``benchmarks/results/voice_ceiling.json``; prints a table."""
    from bench_text import _alignment

    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.common import split_clips
    from facegraph.nodes.io.corpus import grid_sentence, read_clip_landmarks
    from facegraph.nodes.io.media import read_audio
    from facegraph.nodes.speech.common import full_params
    from facegraph.nodes.speech.network import network_inputs
    from facegraph.nodes.speech.nodes_network import DEFAULT_WARPS
    from facegraph.nodes.speech.vtln import WarpEstimator
    from facegraph.nodes.text.align import Aligner, grid_clips
    from facegraph.nodes.text.unitsel import build_units
    from facegraph.runtime.paths import data_root
    root, base = data_root() / "grid_s1", data_root() / "grid_others"
    names = grid_clips(root)
    train, _ = split_clips(names)
    aam, tracks = sample_model()
    alignment, _ = _alignment(root, names)
    units = build_units(aam, tracks, alignment, [c for c in train if c in alignment["clips"]])
    _, _, corpus, _, held, feats, phones = load_sample()
    net, _ = study_network(corpus, tracks, aam, train, feats, phones, voice_graph_params(),
                           DEFAULT_WARPS)
    # the network reads each recording's MFCCs at its VTLN warp, as in voice_to_face (GRID s1's
    # held-out and validation clips all keep warp 1: voice_vtln_warps)
    others, warps = vtln_others(other_speakers(), WarpEstimator().fit([feats[c] for c in train]))
    aligner = Aligner()
    out = {}
    for c, o in others.items():
        w = read_audio(base / "video" / f"{c}.mpg")
        forced = aligner.align(w.mono(), w.sr, grid_sentence(c), c)
        t0, t1 = _speech_span(forced)
        pause = np.r_[0:max(t0 - 1, 1), t1 + 1:len(o.face)]

        def rest(x):
            return float((np.nanmean(x[pause]) - np.nanmean(x[t0:t1])) / np.nanstd(x))

        preds = {"transcript": opening(aam.landmarks(units.synthesize(forced)[0])),
                 "recognised": opening(aam.landmarks(units.synthesize(o.phones)[0])),
                 "network": predicted_opening(net, o.features, aam, o.phones)}
        row = {}
        for key, p in preds.items():
            T = min(len(p), len(o.face))
            for ref in ("face", "dlib"):
                row[f"{key}_{ref}"] = _r(p[:T], getattr(o, ref)[:T])
            row[f"{key}_speech_r"] = _r(p[t0:t1], o.face[t0:t1])
        row["rest_ref_sd"], row["rest_net_sd"] = rest(o.face), rest(preds["network"])
        lags = lagged_r(preds["network"], o.face)
        row["network_best_lag"] = int(max(lags, key=lags.get))
        row["network_best_lag_r"] = lags[row["network_best_lag"]]
        labels = read_clip_landmarks(base / "landmarks" / c)
        f = np.array(sorted(labels))
        gap = opening(np.stack([labels[k] for k in f]))
        row["face_minus_label_px"] = float(np.nanmean(np.abs(o.face[f] - gap)))
        row["dlib_minus_label_px"] = float(np.nanmean(np.abs(o.dlib[f] - gap)))
        row["face_sd_px"], row["align_score"] = float(np.nanstd(o.face)), float(forced["score"])
        row["vtln_warp"] = warps[c]
        out[c] = row
        print(f"{c:16s} " + " ".join(f"{k} {v:.2f}" for k, v in row.items()), flush=True)
    print("mean " + " ".join(f"{k} {np.mean([r[k] for r in out.values()]):.3f}"
                             for k in next(iter(out.values()))))
    print("min  " + " ".join(f"{k} {np.min([r[k] for r in out.values()]):.3f}"
                             for k in next(iter(out.values()))))
    out = {"others": out, "grid_s1_heldout": {}, "blend": {}}
    # GRID s1's own held-out clips, the same measures (his forced alignment of the corpus)
    s1 = out["grid_s1_heldout"]
    for c in (c for c in held if c in alignment["clips"]):
        t0, t1 = _speech_span(alignment["clips"][c])
        ref = opening(tracks[c]["landmarks"])
        p = predicted_opening(net, feats[c], aam, phones[c])
        pause = np.r_[0:max(t0 - 1, 1), t1 + 1:len(ref)]
        for k, v in (("rest_ref_sd", (ref[pause].mean() - ref[t0:t1].mean()) / ref.std()),
                     ("rest_net_sd", (p[pause].mean() - p[t0:t1].mean()) / p.std()),
                     ("network_speech_r", _r(p[t0:t1], ref[t0:t1])),
                     ("network_lag1_r", lagged_r(p, ref)[1])):
            s1.setdefault(k, []).append(float(v))
    s1.update({k: float(np.mean(v)) for k, v in s1.items()})
    print("GRID s1 held out: " + " ".join(f"{k} {v:.3f}" for k, v in s1.items()))
    # the network blended with unit selection from the recognised phones, AAM parameters
    # w * network + (1 - w) * unit selection; w to be chosen on the validation clips
    sets = {"validation": [(c, feats[c], phones[c], opening(tracks[c]["landmarks"]), c)
                           for c in validation_clips(net, train, DEFAULT_WARPS)],
            "heldout": [(c, feats[c], phones[c], opening(tracks[c]["landmarks"]), None)
                        for c in held],
            "others": [(c, o.features, o.phones, o.face, None) for c, o in others.items()]}
    weights = np.round(np.arange(0.5, 1.001, 0.1), 2)
    for name, items in sets.items():
        rs = {float(w): [] for w in weights}
        for c, f, ph, ref, own in items:
            pn = full_params(_predict(net)(network_inputs(net, f, ph)), aam.default_similarity)
            ex = units.clip_names_.index(own) if own in units.clip_names_ else None
            pu = units.synthesize(ph, exclude_clip=ex)[0]   # never the clip's own recording
            T = min(len(pn), len(pu), len(ref))
            for w in weights:
                rs[float(w)].append(_r(opening(aam.landmarks(w * pn[:T] + (1 - w) * pu[:T])),
                                       ref[:T]))
        out["blend"][name] = {w: {"mean": float(np.mean(v)), "min": float(np.min(v))}
                              for w, v in rs.items()}
        print(f"blend {name}: " + " ".join(f"{w:.1f} {np.mean(v):.3f}/{np.min(v):.2f}"
                                           for w, v in rs.items()), flush=True)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "voice_ceiling.json").write_text(json.dumps(out, indent=1))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--study", action="store_true", help="the input study (several minutes)")
    ap.add_argument("--rows", type=int, nargs="*", help="only these rows of the study")
    ap.add_argument("--vtln", action="store_true", help="the test-time VTLN measurement")
    ap.add_argument("--ceiling", action="store_true",
                    help="unit selection from the true transcript vs the grid_others mouths")
    args = ap.parse_args(argv)
    if args.ceiling:
        ceiling()
        return
    if args.vtln:
        vtln_study()
        return
    if args.study:
        study(args.rows)
        return
    figures = run(args.quick)
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "voice.json").write_text(json.dumps({"figures": figures}, indent=2))
    for k, v in figures.items():
        print(f"{k:42s} {v['value']:.4g} {v['unit']}  {v.get('note', '')}")


if __name__ == "__main__":
    main()
