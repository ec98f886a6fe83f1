#!/usr/bin/env bash
# Quick start: install facegraph (editable) and run the main job on the sample data:
# text -> speech + face video with sound (out/text_to_face.mp4).
# Extra arguments go to `facegraph run`, e.g.  bash quickstart.sh --set text="place red at c four please"
set -euo pipefail
cd "$(dirname "$0")"
python3 -m pip install -q -e . 2>&1 | grep -v "Running pip as the 'root' user" || true
python3 -m facegraph run graphs/text_to_face.json "$@"
