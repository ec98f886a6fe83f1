"""A cartoon face drawn from 68 iBUG landmarks: the stylised end of the range of face models.

The same mapped shape that drives a photoreal AAM target drives this one: filled regions for
skin, lips, mouth, eyes and brows, then outlines, in a small palette taken from a face image (the
target's mean appearance) or chosen. Drawing is OpenCV polygon filling with ``cv2.LINE_AA`` and
sub-pixel vertices (``shift``), a fraction of a millisecond per frame.

iBUG 68 regions (0-based): jaw 0-16, brows 17-21 and 22-26, nose bridge 27-30, nostrils 31-35,
eyes 36-41 and 42-47, outer lip 48-59, inner lip 60-67.
"""

from __future__ import annotations

import cv2
import numpy as np

from facegraph.runtime import InputError

__all__ = ["REGIONS", "DEFAULT_PALETTE", "palette_from_image", "palette_from_model",
           "resolve_palette", "render_cartoon", "draw_cartoon"]

REGIONS = {
    "jaw": np.arange(0, 17), "brow_r": np.arange(17, 22), "brow_l": np.arange(22, 27),
    "nose_bridge": np.arange(27, 31), "nostrils": np.arange(31, 36),
    "eye_r": np.arange(36, 42), "eye_l": np.arange(42, 48),
    "lips_outer": np.arange(48, 60), "lips_inner": np.arange(60, 68),
}

DEFAULT_PALETTE = {
    "background": (214, 226, 236), "skin": (236, 196, 164), "lips": (196, 96, 96),
    "mouth": (92, 34, 40), "eye_white": (246, 246, 242), "iris": (70, 52, 40),
    "brows": (88, 64, 48), "outline": (70, 46, 36),
}
_SHIFT = 4           # sub-pixel vertex precision for OpenCV drawing (1/16 pixel)
_ONE = 1 << _SHIFT


def _check_landmarks(landmarks, what="landmarks"):
    lm = np.asarray(landmarks, dtype=np.float64)
    if lm.ndim != 3 or lm.shape[1:] != (68, 2):
        raise InputError(f"{what}: the cartoon renderer needs (T, 68, 2) iBUG landmarks, "
                         f"got shape {lm.shape}")
    return lm


def _skin_outline(pts):
    """The face outline: jaw and brows, the brows lifted a little to give a forehead."""
    brows = pts[17:27].copy()
    lift = 0.18 * (pts[8, 1] - pts[27, 1])          # a fraction of the nose-to-chin height
    brows[:, 1] -= lift
    return cv2.convexHull(np.vstack([pts[0:17], brows]).astype(np.float32))[:, 0]


def _fixed(points):
    return np.round(np.asarray(points) * _ONE).astype(np.int32)


def _masks(image_shape, pts):
    """Region masks (uint8 0/1) of a face whose landmarks are ``pts`` in an image."""
    h, w = image_shape[:2]
    face_w = np.linalg.norm(pts[16] - pts[0])

    def poly(points, thick=0):
        m = np.zeros((h, w), np.uint8)
        if thick:
            cv2.polylines(m, [np.round(points).astype(np.int32)], False, 1, max(1, int(thick)))
        else:
            cv2.fillPoly(m, [np.round(points).astype(np.int32)], 1)
        return m

    skin = poly(_skin_outline(pts))
    eyes = poly(pts[36:42]) | poly(pts[42:48])
    brows = poly(pts[17:22], 0.04 * face_w) | poly(pts[22:27], 0.04 * face_w)
    outer, inner = poly(pts[48:60]), poly(pts[60:68])
    nose = poly(np.vstack([pts[27:28], pts[31:36]]))
    grow = np.ones((3, 3), np.uint8)
    features = cv2.dilate(eyes | brows | outer | nose, grow, iterations=max(1, int(0.03 * face_w)))
    core = cv2.erode(skin, grow, iterations=max(1, int(0.04 * face_w)))
    return {"skin": core & (1 - features), "lips": outer & (1 - cv2.dilate(inner, grow)),
            "mouth": cv2.erode(inner, grow), "eyes": cv2.erode(eyes, grow),
            "brows": brows & skin}


def palette_from_image(image, landmarks, base=None):
    """A palette sampled from a face: the median colour of each region.

    Parameters
    ----------
    image : np.ndarray [shape=(H, W, 3), dtype=uint8]
        RGB; a video frame or an AAM's mean appearance image in its reference frame.
    landmarks : np.ndarray [shape=(68, 2)]
        x, y in the image's 0-based pixels.
    base : dict or None
        Colours used where a region has too few pixels (default: :data:`DEFAULT_PALETTE`).

    Returns
    -------
    dict
        name -> (r, g, b) ints: ``background, skin, lips, mouth, eye_white, iris, brows, outline``.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise InputError(f"palette_from_image: image must be (H, W, 3) RGB, got {img.shape}")
    pts = _check_landmarks(np.asarray(landmarks)[None], "palette_from_image landmarks")[0]
    pal = dict(DEFAULT_PALETTE if base is None else base)
    masks = _masks(img.shape, pts)

    def median(mask, q=50):
        sel = img[mask > 0]
        sel = sel[sel.sum(1) > 0]         # outside an AAM's mask the reference image is black
        return None if len(sel) < 8 else tuple(int(v) for v in np.percentile(sel, q, axis=0))

    for name, region, q in (("skin", "skin", 50), ("lips", "lips", 50), ("brows", "brows", 15)):
        c = median(masks[region], q)
        if c is not None:
            pal[name] = c
    skin = np.array(pal["skin"], float)
    # The brow stroke mixes hair and skin: keep it clearly darker than the skin.
    pal["brows"] = tuple(int(v) for v in np.minimum(pal["brows"], skin * 0.6))
    lips = np.array(pal["lips"], float)
    # Lips in a frame are often close to skin: push them 35% further from it, towards red.
    pal["lips"] = tuple(int(v) for v in np.clip(lips + 0.35 * (lips - skin)
                                                + [12, -8, -8], 0, 255))
    mouth = median(masks["mouth"])
    pal["mouth"] = tuple(int(v) for v in (np.array(mouth) * 0.6 if mouth is not None
                                          else lips * 0.45))
    iris = median(masks["eyes"], 15)
    if iris is not None:
        pal["iris"] = tuple(int(v) for v in np.array(iris) * 0.8)
    pal["outline"] = tuple(int(v) for v in skin * 0.42)
    return pal


def palette_from_model(model):
    """The palette of an AAM's mean appearance (``model.appearance_image`` at its mean shape)."""
    try:
        image = model.appearance_image(np.zeros(int(model.n_app)))
        return palette_from_image(image, np.asarray(model.shape_mean))
    except AttributeError as exc:
        raise InputError(f"palette_from_model: not an AAM ({exc})") from None


def resolve_palette(palette=None, model=None):
    """A full palette from ``None``/``"default"``, ``"model"`` (needs ``model``), or a dict of
    overrides (name -> [r, g, b]) applied over the model's palette (or the default one)."""
    if palette is None:
        palette = "model" if model is not None else "default"
    if isinstance(palette, str):
        if palette == "default":
            return dict(DEFAULT_PALETTE)
        if palette == "model":
            if model is None:
                raise InputError("palette 'model' needs a model (connect the model input)")
            return palette_from_model(model)
        raise InputError(f"palette must be 'default', 'model' or a dict, got {palette!r}")
    if not isinstance(palette, dict):
        raise InputError(f"palette must be 'default', 'model' or a dict, got {palette!r}")
    out = palette_from_model(model) if model is not None else dict(DEFAULT_PALETTE)
    for name, colour in palette.items():
        if name not in DEFAULT_PALETTE:
            raise InputError(f"palette: unknown colour {name!r} (known: {sorted(DEFAULT_PALETTE)})")
        c = np.asarray(colour)
        if c.shape != (3,) or not np.all((c >= 0) & (c <= 255)):
            raise InputError(f"palette[{name!r}] must be [r, g, b] in 0..255, got {colour!r}")
        out[name] = tuple(int(v) for v in c)
    return out


def draw_cartoon(canvas, pts, palette, line_scale=1.0, eye_scale=1.35):
    """Draw one cartoon face into ``canvas`` (uint8 (H, W, 3) RGB, modified in place).

    Parameters
    ----------
    canvas : np.ndarray [shape=(H, W, 3), dtype=uint8]
    pts : np.ndarray [shape=(68, 2)]
        x, y in 0-based pixels of ``canvas``.
    palette : dict
        A full palette (:func:`resolve_palette`).
    line_scale : float
        Multiplies the outline thickness.
    eye_scale : float
        Eyes are drawn this much larger about their centre (a cartoon's big eyes; at video
        sizes a real eye is only a few pixels high).
    """
    if not np.all(np.isfinite(pts)):
        return canvas
    aa = cv2.LINE_AA
    col = {k: tuple(int(c) for c in v) for k, v in palette.items()}
    face_w = float(np.linalg.norm(pts[16] - pts[0]))
    line = max(1, int(round(face_w / 110.0 * line_scale)))
    fx = _fixed

    outline = _skin_outline(pts)
    cv2.fillPoly(canvas, [fx(outline)], col["skin"], aa, _SHIFT)
    cv2.polylines(canvas, [fx(outline)], True, col["outline"], line, aa, _SHIFT)
    # Eyes: white, an iris sized by the eye's opening, the lid line.
    for idx in (REGIONS["eye_r"], REGIONS["eye_l"]):
        eye = pts[idx]
        eye = eye.mean(0) + eye_scale * (eye - eye.mean(0))
        cv2.fillPoly(canvas, [fx(eye)], col["eye_white"], aa, _SHIFT)
        opening = 0.5 * (np.linalg.norm(eye[1] - eye[5]) + np.linalg.norm(eye[2] - eye[4]))
        radius = min(0.55 * opening, 0.24 * np.linalg.norm(eye[3] - eye[0]))
        if radius * _ONE >= 4:
            cv2.circle(canvas, tuple(fx(eye.mean(0))), int(radius * _ONE), col["iris"], -1, aa,
                       _SHIFT)
        cv2.polylines(canvas, [fx(eye)], True, col["outline"], line, aa, _SHIFT)
    # Brows: thick strokes.
    for idx in (REGIONS["brow_r"], REGIONS["brow_l"]):
        cv2.polylines(canvas, [fx(pts[idx])], False, col["brows"],
                      max(2, int(round(0.035 * face_w))), aa, _SHIFT)
    # Nose: the bridge and the base.
    cv2.polylines(canvas, [fx(pts[27:31])], False, col["outline"], line, aa, _SHIFT)
    cv2.polylines(canvas, [fx(pts[31:36])], False, col["outline"], line, aa, _SHIFT)
    # Mouth: lips, the opening, the outline.
    cv2.fillPoly(canvas, [fx(pts[48:60])], col["lips"], aa, _SHIFT)
    cv2.fillPoly(canvas, [fx(pts[60:68])], col["mouth"], aa, _SHIFT)
    cv2.polylines(canvas, [fx(pts[48:60])], True, col["outline"], line, aa, _SHIFT)
    return canvas


def render_cartoon(landmarks, frame_size, palette=None, *, line_scale=1.0, eye_scale=1.35,
                   background=None):
    """Render cartoon faces from landmarks.

    Parameters
    ----------
    landmarks : np.ndarray [shape=(T, 68, 2)]
        x, y in 0-based pixels of the output frames (iBUG 68 order). A frame with NaN
        landmarks is drawn as background only.
    frame_size : (H, W)
        Output size in pixels.
    palette : dict, str or None
        See :func:`resolve_palette` (without a model: ``"default"`` or a dict of overrides).
    line_scale : float
        Multiplies the outline thickness.
    eye_scale : float
        Eye enlargement about their centres (1: as the landmarks say).
    background : np.ndarray [shape=(T, H, W, 3) or (H, W, 3), dtype=uint8], optional
        Images to draw over instead of the palette's background colour.

    Returns
    -------
    np.ndarray [shape=(T, H, W, 3), dtype=uint8]
        RGB frames.
    """
    lm = _check_landmarks(landmarks)
    try:
        h, w = (int(v) for v in frame_size)
    except (TypeError, ValueError):
        raise InputError(f"frame_size must be (height, width), got {frame_size!r}") from None
    if h <= 0 or w <= 0:
        raise InputError(f"frame_size must be positive, got {frame_size!r}")
    pal = palette if isinstance(palette, dict) and set(DEFAULT_PALETTE) <= set(palette) \
        else resolve_palette(palette)
    out = np.empty((len(lm), h, w, 3), np.uint8)
    if background is None:
        out[:] = np.array(pal["background"], np.uint8)
    else:
        bg = np.asarray(background, np.uint8)
        if bg.shape[-3:] != (h, w, 3):
            raise InputError(f"background must be ({h}, {w}, 3) images, got {bg.shape}")
        out[:] = bg
    for t in range(len(lm)):
        draw_cartoon(out[t], lm[t], pal, line_scale, eye_scale)
    return out
