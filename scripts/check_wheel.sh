#!/usr/bin/env bash
# CI: the project as a user installs it. Builds a wheel from this checkout, installs it
# into a fresh virtual environment outside the checkout, and runs the tool from there:
# `tpods analyze --json`, a short `tpods eval`, `tpods dataset generate / verify / info`.
# Then installs Hugging Face `datasets` into the same environment and shows that both
# work: `datasets.load_dataset` exists, the `tpods dataset` commands still run, and
# `datasets.load_dataset(DIR)` loads a generated dataset's truth (the card's one-liner).
# Also checks that tpods_vision is the only top-level name the wheel installs.
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
PY=${PYTHON:-python3}
work=$(mktemp -d "${TMPDIR:-/tmp}/tpods-wheel.XXXXXX")
trap 'rm -rf "$work"' EXIT
echo "wheel check in $work" >&2

.venv/bin/python -m pip wheel -q --no-deps -w "$work/dist" "$repo"
whl=$(ls "$work"/dist/tpods_vision-*.whl)
"$PY" - "$whl" <<'PYEOF'
import sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
tops = sorted({n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")})
assert tops == ["tpods_vision"], f"wheel installs top-level names {tops}, expected only tpods_vision"
for need in ("tpods_vision/configs/module.toml", "tpods_vision/configs/scenarios/static-0.5m.toml",
             "tpods_vision/datasets/FORMAT.md", "tpods_vision/commands/run.py"):
    assert need in names, f"wheel lacks {need}"
print(f"wheel: {len(names)} files, top-level names {tops}")
PYEOF

"$PY" -m venv "$work/venv"
V="$work/venv/bin"
"$V/python" -m pip install -q --upgrade pip
"$V/python" -m pip install -q "$whl"
cd "$work"   # outside the checkout: nothing of the repository is importable from here
"$V/python" -c "import tpods_vision, sys; assert 'moderngl' not in sys.modules; print('import tpods_vision:', tpods_vision.__file__)"
"$V/tpods" analyze --json > analyze.json
"$V/python" -c "import json; d = json.load(open('analyze.json')); assert d, 'empty analyze output'"
"$V/tpods" eval --duration-scale 0.05 --out "$work/eval" > eval.txt
head -3 eval.txt
recipe=$("$V/python" -c "from tpods_vision.resources import config_path; print(config_path('datasets', 'default.toml'))")
"$V/tpods" dataset generate "$recipe" --out "$work/ds" --workers 1 --no-progress > /dev/null
"$V/tpods" dataset verify "$work/ds" > /dev/null
"$V/tpods" dataset info "$work/ds" --sheet "$work/sheet.png" > /dev/null

# Hugging Face datasets beside tpods-vision: both must keep working.
"$V/python" -m pip install -q datasets
"$V/python" -c "import datasets; assert callable(datasets.load_dataset); print('huggingface datasets', datasets.__version__, 'imports; load_dataset exists')"
"$V/python" -c "from tpods_vision import datasets as ds; assert callable(ds.open)"
"$V/tpods" dataset verify "$work/ds" > /dev/null
"$V/tpods" dataset info "$work/ds" --json > info.json
"$V/python" -c "import json; json.load(open('info.json'))"
"$V/tpods" eval --dataset "$work/ds" > /dev/null
# the dataset card's one-liner: the folder is a Hugging Face Parquet dataset (its
# README.md front matter names truth/*.parquet); HF's cache stays in the temp folder
HF_HOME="$work/hf" HF_HUB_OFFLINE=1 "$V/python" - "$work/ds" <<'PYEOF'
import json, sys
import datasets
d = sys.argv[1]
truth = datasets.load_dataset(d, split="train")
n = json.load(open(f"{d}/manifest.json"))["counts"]["images"]
assert truth.num_rows == n, (truth.num_rows, n)
from tpods_vision.datasets.hf import load_truth
row = load_truth(d, images=True)[0]
assert row["image"].size[0] > 0 and len(row["T_w_c"]) == 16
print(f"huggingface load_dataset(DIR): {truth.num_rows} rows, columns {truth.column_names}")
PYEOF
echo "wheel check passed: tpods analyze / eval / dataset run from a wheel install, beside Hugging Face datasets"
