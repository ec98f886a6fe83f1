"""Phone and viseme timelines for animators, as JSON and TSV (the shape of Rhubarb Lip Sync's
output: ``mouthCues`` with ``start``, ``end`` and ``value``; TSV lines ``start<TAB>value``).

Two viseme sets: ``"rhubarb"``, Rhubarb's nine mouth shapes (Preston Blair's A-H plus X for
rest), from the fixed table :data:`RHUBARB`; ``"data"``, the clusters learned from the AAM
trajectories (:meth:`UnitIndex.similarity_report`), named ``V1``, ``V2``, ... largest first.
"""

from __future__ import annotations

import json
from pathlib import Path

from facegraph.nodes.io.pts import atomic_write_text
from facegraph.runtime import InputError

from .phones import PHONES, check_track

# Rhubarb Lip Sync's mouth shapes: A closed (M B P), B slightly open with clenched teeth (most
# consonants, EE), C open (EH, AE), D wide open (AA), E slightly rounded (AO, ER), F puckered
# (UW, OW, W), G upper teeth on the lower lip (F V), H tongue up (long L), X rest (silence).
RHUBARB = {
    "P": "A", "B": "A", "M": "A",
    "K": "B", "G": "B", "S": "B", "Z": "B", "T": "B", "D": "B", "N": "B", "NG": "B", "CH": "B",
    "JH": "B", "SH": "B", "ZH": "B", "TH": "B", "DH": "B", "Y": "B", "HH": "B", "IY": "B",
    "IH": "B", "R": "B",
    "EH": "C", "AE": "C", "EY": "C", "AH": "C",
    "AA": "D", "AW": "D", "AY": "D",
    "AO": "E", "ER": "E", "OY": "E",
    "UW": "F", "OW": "F", "W": "F", "UH": "F",
    "F": "G", "V": "G",
    "L": "H",
    "SIL": "X", "SP": "X",
}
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


def timeline(track, *, visemes="rhubarb", groups=None, source=""):
    """A JSON-able timeline: ``{"metadata", "phones", "mouthCues"}``; consecutive phones with
    the same viseme merge into one cue. Times in seconds, rounded to ms."""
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
    duration = phones[-1]["end"] if phones else 0.0
    return {"metadata": {"soundFile": source, "duration": duration, "visemes": visemes,
                         "phoneSet": "arpabet-nostress"},
            "phones": phones, "mouthCues": cues}


def timeline_tsv(tl, key="mouthCues"):
    """Rhubarb's TSV: one ``start<TAB>value`` line per cue, then the end time with ``X``."""
    rows = [f"{c['start']:.3f}\t{c['value']}" for c in tl[key]]
    if tl[key]:
        rows.append(f"{tl[key][-1]['end']:.3f}\t{'X' if key == 'mouthCues' else 'SIL'}")
    return "\n".join(rows) + "\n"


def write_timeline(path, tl):
    """Write ``<stem>.json`` (everything) and ``<stem>.tsv`` (mouth cues) and
    ``<stem>.phones.tsv`` beside each other; returns the paths written."""
    path = Path(path)
    stem = path.with_suffix("") if path.suffix.lower() in (".json", ".tsv") else path
    out = [stem.with_suffix(".json"), stem.with_suffix(".tsv"),
           stem.with_name(stem.name + ".phones.tsv")]
    stem.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out[0], json.dumps(tl, indent=1))
    atomic_write_text(out[1], timeline_tsv(tl, "mouthCues"))
    atomic_write_text(out[2], timeline_tsv(tl, "phones"))
    return [str(p) for p in out]
