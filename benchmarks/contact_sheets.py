#!/usr/bin/env python3
"""Contact sheets of the face graphs' output, for looking at motion and seams frame by frame.

    python benchmarks/contact_sheets.py [--tag after] [--out docs/figures]
    python benchmarks/contact_sheets.py --seams-3d | --faces-3d [--tag after] | --folds-3d

Runs ``text_to_face``, ``voice_to_face``, ``clone_batch`` (one clip, onto the woman) and
``preview`` offscreen (the dense 3D face, turning through 240 degrees) into
``out/sheets/`` and writes, per graph, ``<graph>_<tag>.png``: eight frames spread over the clip
(top rows) and a map of where the picture changes (per-pixel standard deviation over time,
brightened; a talking photograph shows only a small box around the mouth).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RUNS = {
    "text_to_face": ["graphs/text_to_face.json", "--set", "text=place green with q nine soon"],
    "voice_to_face": ["graphs/voice_to_face.json", "--set", "audio=data:grid_s1/video/bgah2p.mpg"],
    "clone": ["graphs/clone_batch.json", "--map", "clip=bbie8n"],
    "3d": ["graphs/preview.json", "--set", "offscreen=true", "--set", "spin=80"],
}


def sheet(frames, *, n=8, title=""):
    """uint8 RGB image: ``n`` frames in two rows, then the change map beside a still."""
    frames = np.asarray(frames)
    T, H, W = frames.shape[:3]
    pick = np.linspace(0, T - 1, n).round().astype(int)
    tiles = [frames[i].copy() for i in pick]
    for img, i in zip(tiles, pick):
        cv2.putText(img, f"{i}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
    rows = [np.concatenate(tiles[r * n // 2:(r + 1) * n // 2], axis=1) for r in range(2)]
    sd = frames.astype(np.float32).std(axis=0).mean(axis=2)
    change = np.clip(sd * 12, 0, 255).astype(np.uint8)
    change = np.ascontiguousarray(cv2.applyColorMap(change, cv2.COLORMAP_INFERNO)[..., ::-1])
    moved = float((sd > 2.0).mean())
    cv2.putText(change, f"changing: {100 * moved:.0f}% of pixels", (4, 14),
                cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1)
    last = np.concatenate([frames[pick[0]], change] + [np.zeros_like(change)] * (n // 2 - 2), 1)
    out = np.concatenate(rows + [last], axis=0)
    band = np.zeros((22, out.shape[1], 3), np.uint8)
    cv2.putText(band, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    return np.concatenate([band, out], axis=0)


def seams_3d(path, yaws=(0, 40, -40, 150)):
    """Before/after of the 3D seams on the sample model's mean face (dense model from
    ``aam.dense_model``'s defaults): top row the first texture (2 px erosion, nearest-pixel fill,
    texture coordinates clamped to the reference frame) with the back drawn, bottom row the
    current defaults (3 px and the backdrop-coloured edge texels, harmonic fill from the skin,
    the padded atlas, back culled)."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_3d_support import dense_for, mean_params

    from facegraph.nodes.aam import sample_model
    from facegraph.nodes.render.mesh3d import AppearanceTexture, dense_vertices
    aam, _ = sample_model()
    dense = dense_for(aam)
    P = mean_params(aam)
    verts = dense_vertices(dense, aam, P)[0]
    h, w = aam.ref_size   # the old texture coordinates: clamped to the reference frame
    clamped = np.column_stack([np.clip(dense.mean2d[:, 0], 0, w - 1) / (w - 1),
                               1 - np.clip(dense.mean2d[:, 1], 0, h - 1) / (h - 1)])
    rows = []
    for label, fill, cull, uv, pad in (
            ("before", dict(erode=2, fill="nearest", backdrop=False), False, clamped, (0, 0, 0, 0)),
            ("after", {}, True, dense.uv, dense.uv_pad)):
        tex = AppearanceTexture(aam, pad=pad, **fill)(P[0, 4 + aam.n_shape:])
        rows.append(_turned_row(dense.triangles, uv, verts, tex, label, yaws,
                                size=(240, 320), cull_back=cull))
    cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1],
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(path)


def _turned_row(triangles, uv, verts, tex, label, yaws, **renderer):
    """One textured mesh rendered at each yaw, labelled, side by side."""
    from facegraph.nodes.render.mesh3d import MeshRenderer
    tiles = []
    for yaw in yaws:
        with MeshRenderer(triangles, uv, yaw=yaw, **renderer) as r:
            img = r.render(verts, tex)
        cv2.putText(img, f"{label}, yaw {yaw}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45,
                    (255, 255, 0), 1)
        tiles.append(img)
    return np.concatenate(tiles, axis=1)


def faces_3d(path, yaws=(0, 35, -35)):
    """The mean faces of GRID s1 (dense model as in ``seams_3d``) and of FGNET (``build_3d.json``
    on his conversation) in 3D with the current defaults, one row each, front and turned both
    ways: the forehead fill, FGNET's jaw edge, the cheek beside the mouth corners.
    ``sheet_3d_faces_before.png`` is this figure rendered before issue 14's third session."""
    sys.path.insert(0, str(ROOT / "tests"))
    from test_3d_support import dense_for, mean_params

    from facegraph.nodes.aam.dense import DenseAAM
    from facegraph.nodes.face import resolve_face
    from facegraph.nodes.render.mesh3d import AppearanceTexture, dense_vertices
    folder = ROOT / "out" / "sheets" / "fgnet_dense"
    subprocess.run([sys.executable, "-m", "facegraph", "run", str(ROOT / "graphs/build_3d.json"),
                    "--set", "model=fgnet", "--set", "corpus=data:talking_face",
                    "--set", f"out={folder}", "--quiet"], check=True, cwd=ROOT)
    rows = []
    for name in ("grid_s1", "fgnet"):
        aam = resolve_face(name).aam
        dense = DenseAAM.load(folder) if name == "fgnet" else dense_for(aam)
        P = mean_params(aam)
        verts = dense_vertices(dense, aam, P)[0]
        tex = AppearanceTexture(aam, pad=dense.uv_pad)(P[0, 4 + aam.n_shape:])
        rows.append(_turned_row(dense.triangles, dense.uv, verts, tex, name, yaws,
                                size=(360, 360), zoom=1.3))
    cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1],
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(path)


def folds_3d(path, names=("grid_s1", "fgnet", "woman", "man"), size=360):
    """The dense mesh of each face's mean shape (the texture's frame), folded triangles filled
    red and ringed: top row with the harmonic rows of ``RBFMeshFitter.untangle`` only (before),
    bottom row with the folds left relaxed (after)."""
    from facegraph.nodes.aam.dense import RBFMeshFitter, _signed_area, load_face_mesh
    from facegraph.nodes.face import resolve_face
    mesh = load_face_mesh()
    tri = mesh.triangles
    a0 = _signed_area(mesh.vertices, tri)
    reliable = np.abs(a0) > 0.1 * np.median(np.abs(a0))
    rows = []
    for label, relax in (("before", False), ("after", True)):
        tiles = []
        for name in names:
            s0 = np.asarray(resolve_face(name).aam.shape_mean, float).reshape(-1, 2)
            f = RBFMeshFitter().fit(mesh)
            f.untangle(s0, relax=relax)
            V = f.transform(s0)[:, :2]
            bad = np.flatnonzero(reliable & (np.sign(_signed_area(V, tri)) != np.sign(a0)))
            lo, hi = V.min(0), V.max(0)
            k = 0.9 * size / (hi - lo).max()
            P = ((V - (lo + hi) / 2) * k + size / 2).astype(np.float32)
            img = np.zeros((size, size, 3), np.uint8)
            pts = np.round(P * 8).astype(np.int32)        # 3 bits of subpixel precision
            for t in bad:
                cv2.fillPoly(img, [pts[tri[t]]], (255, 40, 40), cv2.LINE_AA, shift=3)
            cv2.polylines(img, list(pts[tri]), True, (110, 110, 110), 1, cv2.LINE_AA, shift=3)
            for t in bad:
                c = P[tri[t]].mean(0)
                cv2.circle(img, (int(c[0]), int(c[1])), 12, (255, 60, 60), 1, cv2.LINE_AA)
            cv2.putText(img, f"{name} {label}: {len(bad)} folded", (4, 14),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 0), 1)
            tiles.append(img)
        rows.append(np.concatenate(tiles, axis=1))
    cv2.imwrite(str(path), np.concatenate(rows, axis=0)[..., ::-1],
                [cv2.IMWRITE_PNG_COMPRESSION, 9])
    print(path)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tag", default="after")
    ap.add_argument("--out", default=str(ROOT / "docs" / "figures"))
    ap.add_argument("names", nargs="*", default=list(RUNS))
    ap.add_argument("--seams-3d", action="store_true",
                    help="only the 3D seams before/after (sheet_3d_seams.png, a few seconds)")
    ap.add_argument("--faces-3d", action="store_true",
                    help="only the 3D mean faces of GRID s1 and FGNET "
                         "(sheet_3d_faces_<tag>.png, under a minute)")
    ap.add_argument("--folds-3d", action="store_true",
                    help="only the dense meshes of the four faces, folded triangles marked, "
                         "before/after (sheet_3d_folds.png, seconds)")
    args = ap.parse_args(argv)
    if args.folds_3d:
        folds_3d(Path(args.out) / "sheet_3d_folds.png")
        return
    if args.seams_3d:
        seams_3d(Path(args.out) / "sheet_3d_seams.png")
        return
    if args.faces_3d:
        faces_3d(Path(args.out) / f"sheet_3d_faces_{args.tag}.png")
        return
    from facegraph.nodes.io.media import read_video
    work = ROOT / "out" / "sheets"
    work.mkdir(parents=True, exist_ok=True)
    for name in args.names:
        video = work / f"{name}_{args.tag}.mp4"
        graph, *sets = RUNS[name]
        cmd = [sys.executable, "-m", "facegraph", "run", str(ROOT / graph), *sets,
               "--set", f"out={video}", "--quiet"]
        subprocess.run(cmd, check=True, cwd=ROOT)
        frames, _, _ = read_video(video)
        if name == "clone":  # side by side: keep the cloned (right) half
            frames = frames[:, :, frames.shape[2] // 2:]
        img = sheet(frames, title=f"{name} ({args.tag}): {' '.join(sets[1::2])}")
        path = Path(args.out) / f"sheet_{name}_{args.tag}.png"
        img = cv2.resize(img, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)  # repo size
        cv2.imwrite(str(path), img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
        print(path)


if __name__ == "__main__":
    main()
