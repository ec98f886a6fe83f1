"""Phone and viseme timelines for animators, in Rhubarb Lip Sync's export formats, so tools that
load Rhubarb's output load these: JSON (``metadata.soundFile``, ``metadata.duration``,
``mouthCues`` with ``start``, ``end`` and ``value``), TSV (``start<TAB>value`` lines, the last one
the end time with ``X``), XML (``<rhubarbResult>`` with ``<mouthCue start= end=>``) and Moho/Anime
Studio switch data (``MohoSwitch1``, then ``frame shape`` lines, frames counted from 1 at
``dat_fps``); plus the ARPAbet phone timeline (``phones`` in the JSON, ``<stem>.phones.tsv``).

Two viseme sets: ``"rhubarb"``, Rhubarb's nine mouth shapes (Preston Blair's A-H plus X for
rest), from the fixed table :data:`RHUBARB`; ``"data"``, the clusters learned from the AAM
trajectories (:meth:`UnitIndex.similarity_report`), named ``V1``, ``V2``, ... largest first.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from xml.sax.saxutils import escape, quoteattr

from facegraph.nodes.common import RHUBARB
from facegraph.nodes.io.pts import atomic_write_text
from facegraph.runtime import InputError

from .phones import PHONES, check_track

# RHUBARB (phone -> Rhubarb mouth shape) lives in nodes/common.py: the speech maps read it too.
assert set(RHUBARB) == set(PHONES)


def viseme_table(visemes="rhubarb", groups=None):
    """phone -> viseme label. ``visemes``: ``"rhubarb"`` or ``"data"`` (needs ``groups``, a
    list of phone lists; phones in no group keep their own name)."""
    if visemes == "rhubarb":
        return dict(RHUBARB)
    if visemes == "data":
        if not groups:
            raise InputError("timeline: visemes='data' needs the learned viseme groups "
                             "(connect a unit index)")
        table = {p: p for p in PHONES}
        for i, g in enumerate(groups):
            for p in g:
                table[p] = f"V{i + 1}"
        return table
    raise InputError(f"timeline: visemes must be 'rhubarb' or 'data', not {visemes!r}")


def timeline(track, *, visemes="rhubarb", groups=None, source="", duration=None):
    """A JSON-able timeline: ``{"metadata", "phones", "mouthCues"}``; consecutive phones with
    the same viseme merge into one cue. Times in seconds, rounded to ms. ``source`` is the
    sound file named in the metadata, ``duration`` its length in seconds (default: the end of
    the last phone)."""
    check_track(track)
    table = viseme_table(visemes, groups)
    phones = [{"start": round(a, 3), "end": round(b, 3), "value": p}
              for p, a, b in zip(track["phone"], track["start_s"], track["end_s"])]
    cues = []
    for ph in phones:
        v = table[ph["value"]]
        if cues and cues[-1]["value"] == v and abs(cues[-1]["end"] - ph["start"]) < 1e-6:
            cues[-1]["end"] = ph["end"]
        else:
            cues.append({"start": ph["start"], "end": ph["end"], "value": v})
    if duration is None:
        duration = phones[-1]["end"] if phones else 0.0
    duration = round(float(duration), 3)
    return {"metadata": {"soundFile": source, "duration": duration, "visemes": visemes,
                         "phoneSet": "arpabet-nostress"},
            "phones": phones, "mouthCues": cues}


def timeline_tsv(tl, key="mouthCues"):
    """Rhubarb's TSV: one ``start<TAB>value`` line per cue, then the end time with ``X``."""
    rows = [f"{c['start']:.3f}\t{c['value']}" for c in tl[key]]
    if tl[key]:
        rows.append(f"{tl[key][-1]['end']:.3f}\t{'X' if key == 'mouthCues' else 'SIL'}")
    return "\n".join(rows) + "\n"


def timeline_xml(tl):
    """Rhubarb's XML: ``<rhubarbResult>`` with ``<metadata>`` and one ``<mouthCue>`` per cue."""
    meta = tl["metadata"]
    rows = ['<?xml version="1.0" encoding="utf-8"?>', "<rhubarbResult>", "  <metadata>",
            f"    <soundFile>{escape(str(meta.get('soundFile', '')))}</soundFile>",
            f"    <duration>{meta['duration']:.3f}</duration>", "  </metadata>", "  <mouthCues>"]
    for c in tl["mouthCues"]:
        start, end = quoteattr(f"{c['start']:.3f}"), quoteattr(f"{c['end']:.3f}")
        rows.append(f"    <mouthCue start={start} end={end}>{escape(c['value'])}</mouthCue>")
    rows += ["  </mouthCues>", "</rhubarbResult>"]
    return "\n".join(rows) + "\n"


def timeline_dat(tl, fps=24.0):
    """Moho (Anime Studio) switch data, as Rhubarb writes it: ``MohoSwitch1``, then one
    ``frame shape`` line per cue (frame 1 is time 0, ``frame = round(start * fps) + 1``; a
    cue starting on the same frame as the next one is dropped), then ``X`` at the end."""
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise InputError(f"timeline: dat_fps must be a positive number, got {fps!r}")
    keys = {}
    for c in tl["mouthCues"]:
        keys[int(round(c["start"] * fps)) + 1] = c["value"]   # later cue wins a shared frame
    if tl["mouthCues"]:
        end = int(round(tl["mouthCues"][-1]["end"] * fps)) + 1
        keys.setdefault(end, "X")
    rows = ["MohoSwitch1"] + [f"{f} {v}" for f, v in sorted(keys.items())]
    return "\n".join(rows) + "\n"


#: the files :func:`write_timeline` writes, by suffix
TIMELINE_FILES = (".json", ".tsv", ".phones.tsv", ".xml", ".dat")


def write_timeline(path, tl, *, dat_fps=24.0):
    """Write ``<stem>.json`` (Rhubarb JSON with the phones too), ``<stem>.tsv``,
    ``<stem>.phones.tsv``, ``<stem>.xml`` and ``<stem>.dat`` (Moho switch data at ``dat_fps``)
    beside each other; returns the paths written, in :data:`TIMELINE_FILES` order."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix.lower() in (".json", ".tsv", ".xml",
                                                          ".dat") else path
    texts = {".json": json.dumps(tl, indent=1), ".tsv": timeline_tsv(tl, "mouthCues"),
             ".xml": timeline_xml(tl), ".dat": timeline_dat(tl, dat_fps),
             ".phones.tsv": timeline_tsv(tl, "phones")}
    stem.parent.mkdir(parents=True, exist_ok=True)
    out = []
    for suffix in TIMELINE_FILES:
        p = stem.with_name(stem.name + suffix)
        atomic_write_text(p, texts[suffix])
        out.append(str(p))
    return out
