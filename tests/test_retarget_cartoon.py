"""render.cartoon on the real sparse landmarks of GRID s1 and grid_others."""

from __future__ import annotations

import numpy as np
import pytest

from facegraph.nodes.io.media import read_video
from facegraph.nodes.io.pts import read_pts
from facegraph.nodes.render.cartoon import (DEFAULT_PALETTE, palette_from_image,
                                            render_cartoon, resolve_palette)
from facegraph.nodes.render.nodes_cartoon import RenderCartoon
from facegraph.runtime import Chunk, InputError, run_node


@pytest.fixture(scope="module")
def labelled(grid_s1):
    frames, _, _ = read_video(grid_s1 / "video" / "bbaf2n.mpg", 0, 31)
    lm = np.stack([read_pts(grid_s1 / "landmarks" / "bbaf2n" / f"{i:04d}.pts") for i in (0, 30)])
    return frames[[0, 30]], lm


def test_regions_land_where_the_landmarks_are(labelled):
    frames, lm = labelled
    pal = palette_from_image(frames[0], lm[0])
    out = render_cartoon(lm, (288, 360), pal)
    assert out.shape == (2, 288, 360, 3) and out.dtype == np.uint8
    for t in range(2):
        pts = lm[t]
        def at(p):
            return out[t, int(round(p[1])), int(round(p[0]))].astype(int)
        cheek = 0.5 * (pts[2] + pts[31])
        assert np.abs(at(cheek) - pal["skin"]).max() <= 2
        assert np.abs(at([5, 5]) - pal["background"]).max() <= 2
        lip = 0.5 * (pts[51] + pts[62])    # between the outer and inner upper lip
        assert np.abs(at(lip) - pal["lips"]).max() <= 30
        x0, y0 = np.floor(pts[36:42].min(0)).astype(int)
        x1, y1 = np.ceil(pts[36:42].max(0)).astype(int)
        box = out[t, y0:y1 + 1, x0:x1 + 1].reshape(-1, 3)
        assert np.all(box == pal["eye_white"], axis=1).sum() >= 5     # the white of the eye
        assert np.all(box == pal["iris"], axis=1).sum() >= 3          # and its iris
    # The palette is sampled from the frame: skin near the frame's cheek colour.
    cheek_px = frames[0][int(cheek[1]) - 3:int(cheek[1]) + 3, int(cheek[0]) - 3:int(cheek[0]) + 3]
    assert np.abs(np.median(cheek_px.reshape(-1, 3), 0) - pal["skin"]).max() < 40
    # Anti-aliased: the outline produces intermediate colours, not just the palette's.
    assert len(np.unique(out[0].reshape(-1, 3), axis=0)) > 20


def test_open_mouth_draws_more_mouth(grid_s1):
    """Frames with a wider inner-lip opening paint more mouth-coloured pixels."""
    pts_dir = grid_s1 / "landmarks"
    lms = np.stack([read_pts(p) for p in sorted(pts_dir.glob("b*/*.pts"))[:60]])
    opening = np.linalg.norm(lms[:, 66] - lms[:, 62], axis=1)
    lo, hi = lms[np.argmin(opening)], lms[np.argmax(opening)]
    out = render_cartoon(np.stack([lo, hi]), (288, 360), "default")
    mouth = np.all(out == DEFAULT_PALETTE["mouth"], axis=-1).sum((1, 2))
    assert mouth[1] > mouth[0] + 50


def test_node_runs_on_a_landmarks_stream(labelled):
    _, lm = labelled
    chunk = Chunk(lm, np.array([0, 1_200_000]), {"fps": 25.0, "frame_size": (288, 360)})
    out = run_node(RenderCartoon, {"palette": {"skin": [200, 150, 120]}},
                   {"landmarks": chunk})["frames"]
    assert out.data.shape == (2, 288, 360, 3) and out.meta["fps"] == 25.0
    np.testing.assert_array_equal(out.t_us, chunk.t_us)
    half = run_node(RenderCartoon, {"frame_size": [144, 180]},
                    {"landmarks": chunk.replace(data=lm / 2)})["frames"]
    assert half.data.shape == (2, 144, 180, 3)


def test_bad_input(labelled):
    _, lm = labelled
    with pytest.raises(InputError, match="68, 2"):
        render_cartoon(lm[:, :60], (288, 360))
    with pytest.raises(InputError, match="unknown colour"):
        resolve_palette({"hair": [0, 0, 0]})
    with pytest.raises(InputError, match="needs a model"):
        resolve_palette("model")
    with pytest.raises(InputError, match="frame size"):
        run_node(RenderCartoon, {}, {"landmarks": Chunk(lm, [0, 1])})
