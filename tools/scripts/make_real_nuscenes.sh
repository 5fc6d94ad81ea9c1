#!/usr/bin/env bash
# The real labelled frames of the transfer study, from the shared nuScenes v1.0-mini scene-0916 subset:
#
#   tools/scripts/make_real_nuscenes.sh ROOT_SHARED OUT
#
# ROOT_SHARED: the shared folder nuscenes-mini-scene-0916 (or the folder holding it). Writes, under OUT:
#   nuscenes_0916/  a DATA_PATH for VERSION v1.0-mini: v1.0-mini/v1.0-mini/ links the shared tables and adds the
#                   four the devkit needs (log, attribute, visibility, map), v1.0-mini/samples links the shared
#                   scans, v1.0-mini/maps/placeholder.png is the (empty) map file the devkit checks for, and
#                   v1.0-mini/nuscenes_infos_1sweeps_all.pkl holds the 41 one-sweep infos;
#   real0916_test/  labelled (frames 0-13) and test (29-40) with every object of the labelled frames removed
#                   (tools/split_scene.py), each a DATA_PATH;
#   real0916_val/   validation (16-26), as recorded: it shares objects with the labelled frames (the scene is a car
#                   park; see docs/transfer_study.md) and only chooses.
# Nothing is copied from ROOT_SHARED (links only). PYTHON picks the interpreter (default: the repository's
# .venv/bin/python, else python3).
set -euo pipefail
if [ $# -ne 2 ]; then
    echo "usage: $0 ROOT_SHARED OUT" >&2
    exit 2
fi
REPO=$(cd "$(dirname "$0")/../.." && pwd)
SRC=$1
[ -f "$SRC/v1.0-mini/scene.json" ] || SRC=$1/nuscenes-mini-scene-0916
if [ ! -f "$SRC/v1.0-mini/scene.json" ]; then
    echo "$0: no v1.0-mini/scene.json in $1 or $1/nuscenes-mini-scene-0916" >&2
    exit 2
fi
SRC=$(cd "$SRC" && pwd)
mkdir -p "$2"
OUT=$(cd "$2" && pwd)
if [ -z "${PYTHON:-}" ]; then
    if [ -x "$REPO/.venv/bin/python" ]; then PYTHON=$REPO/.venv/bin/python; else PYTHON=python3; fi
fi
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}

ROOT=$OUT/nuscenes_0916/v1.0-mini
rm -rf "$OUT/nuscenes_0916"
mkdir -p "$ROOT/v1.0-mini" "$ROOT/maps"
for table in "$SRC"/v1.0-mini/*.json; do
    ln -s "$table" "$ROOT/v1.0-mini/"
done
ln -s "$SRC/samples" "$ROOT/samples"
: > "$ROOT/maps/placeholder.png"
# log: one record per log of scene.json (logfile, vehicle, date from the lidar file names; the location is not in
# the subset); attribute, visibility: empty; map: one record listing every log, pointing at the placeholder.
"$PYTHON" - "$ROOT/v1.0-mini" <<'PY'
import json, sys
from pathlib import Path

tables = Path(sys.argv[1])
scenes = json.loads((tables / "scene.json").read_text())
samples = {s["token"]: s for s in json.loads((tables / "sample.json").read_text())}
lidar = {d["sample_token"]: d["filename"] for d in json.loads((tables / "sample_data.json").read_text())
         if d["is_key_frame"] and "/LIDAR_TOP/" in d["filename"]}
logs = {}
for scene in scenes:
    logfile = Path(lidar[scene["first_sample_token"]]).name.split("__")[0]  # e.g. n015-2018-10-08-15-36-50+0800
    logs[scene["log_token"]] = {"token": scene["log_token"], "logfile": logfile, "vehicle": logfile.split("-")[0],
                                "date_captured": "-".join(logfile.split("-")[1:4]), "location": ""}
missing = {"log": list(logs.values()), "attribute": [], "visibility": [],
           "map": [{"token": "map-placeholder", "log_tokens": sorted(logs), "category": "semantic_prior",
                    "filename": "maps/placeholder.png"}]}
for name, records in missing.items():
    path = tables / f"{name}.json"
    if not path.exists():  # a shared folder that ships the table keeps its own
        path.write_text(json.dumps(records, indent=1))
PY
"$PYTHON" "$REPO/tools/create_infos.py" nuscenes --root "$OUT/nuscenes_0916" --version v1.0-mini --max_sweeps 1 \
    --split all --quiet
"$PYTHON" "$REPO/tools/split_scene.py" --data "$OUT/nuscenes_0916" --version v1.0-mini --out "$OUT/real0916_test" \
    --force --part labelled=0-13 --part test=29-40
"$PYTHON" "$REPO/tools/split_scene.py" --data "$OUT/nuscenes_0916" --version v1.0-mini --out "$OUT/real0916_val" \
    --force --part validation=16-26
