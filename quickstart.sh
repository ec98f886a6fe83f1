#!/usr/bin/env bash
# Quick start: install facegraph (editable, with the test and landmark extras, so the README's
# test command passes next) and run the main job on the sample data:
# text -> speech + face video with sound (out/text_to_face.mp4).
# Extra arguments go to `facegraph run`, e.g.  bash quickstart.sh --set text="place red at c four please"
set -euo pipefail
cd "$(dirname "$0")"
log=$(mktemp)
if ! python3 -m pip install -q -e ".[test,landmarks]" >"$log" 2>&1; then
  cat "$log"; echo "quickstart: installing facegraph failed (the pip output is above)" >&2; exit 1
fi
rm -f "$log"
echo "facegraph installed; running graphs/text_to_face.json (the first run builds and caches the sample model: a few minutes)" >&2
python3 -m facegraph run graphs/text_to_face.json "$@"
