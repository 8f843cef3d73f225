#!/usr/bin/env bash
# Proves that `asor sim export --format lerobot` writes a dataset that the
# real `lerobot` package loads with its own loader (`LeRobotDataset`),
# offline. Not part of CI: it needs Python 3.10+ and `pip install lerobot`
# (torch included, a few GB).
#
#   scripts/lerobot/check_export.sh [DATA [EPISODES]]
#
# DATA      an episodic dataset (demos or imported); default: record 2
#           episodes with `asor sim record` into a scratch directory
# EPISODES  export the first EPISODES episodes (default 3)
#
# Environment:
#   ASOR          the asor binary (default: target/release/asor, then `asor` on PATH)
#   LEROBOT_VENV  a virtual environment with lerobot (default
#                 ~/.cache/asor/lerobot-venv; created with `pip install lerobot`
#                 when it has no lerobot)
#   KEEP          a directory to keep the export in (default: a scratch
#                 directory, removed at exit)
set -euo pipefail

here=$(cd "$(dirname "$0")/../.." && pwd)
asor=${ASOR:-}
if [ -z "$asor" ]; then
    if [ -x "$here/target/release/asor" ]; then asor=$here/target/release/asor; else asor=asor; fi
fi
venv=${LEROBOT_VENV:-$HOME/.cache/asor/lerobot-venv}
episodes=${2:-3}

if ! "$venv/bin/python" -c 'import lerobot' 2>/dev/null; then
    echo "== creating $venv with lerobot (pip install lerobot)"
    python3 -m venv "$venv"
    "$venv/bin/pip" install --quiet lerobot
fi

scratch=$(mktemp -d)
trap 'rm -rf "$scratch"' EXIT
out=${KEEP:-$scratch/lerobot}

data=${1:-}
if [ -z "$data" ]; then
    data=$scratch/demos
    echo "== recording 2 episodes into $data"
    "$asor" sim record --set demos --tasks "pick up the red bowl,push the blue box" \
        --episodes 1 --seed 11 --out "$data" >/dev/null
fi

echo "== $(basename "$asor") sim export --format lerobot $data $out --episodes $episodes"
"$asor" sim export --format lerobot "$data" "$out" --episodes "$episodes"

echo "== loading with lerobot's LeRobotDataset"
# Offline: no hub access, caches in the scratch directory.
HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 HF_HOME="$scratch/hf" \
    "$venv/bin/python" - "$out" "$data" <<'EOF'
import csv, json, sys
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from lerobot.datasets.lerobot_dataset import CODEBASE_VERSION, LeRobotDataset

root, data = Path(sys.argv[1]), Path(sys.argv[2])
print(f"lerobot {version('lerobot')} (codebase {CODEBASE_VERSION}), datasets {version('datasets')}, torch {torch.__version__}")
ds = LeRobotDataset(repo_id="local/asor", root=root)
print("len:", len(ds))
print("num_episodes:", ds.num_episodes)
print("fps:", ds.fps)
print("robot_type:", ds.meta.robot_type)
print("camera_keys:", ds.meta.camera_keys)
print("tasks:", list(ds.meta.tasks.index))
print("features:")
for k, ft in ds.features.items():
    print(f"  {k}: {ft['dtype']} {list(ft['shape'])} {ft['names']}")
print("stats:", sorted(ds.meta.stats), "each with", sorted(ds.meta.stats["action"]))


def describe(item):
    return {k: (tuple(v.shape), str(v.dtype)) if isinstance(v, torch.Tensor) else repr(v)
            for k, v in item.items()}


item = ds[0]
print("item 0:")
for k, v in describe(item).items():
    print(f"  {k}: {v}")

# The source: episodes in id order, as exported.
eps = sorted(p for p in (data / "episodes").iterdir() if p.name.isdigit())
def rows(ep):
    with open(ep / "steps.csv") as f:
        return list(csv.DictReader(f))
cols = ["gripper"] + [f"joint{i}" for i in range(1, 7)]
def row7(r):
    return torch.tensor([float(r[c]) for c in cols], dtype=torch.float32)

src0 = rows(eps[0])
ok = torch.equal(item["action"], row7(src0[0]))
print("action of item 0:", item["action"].tolist())
print("source row 0 of", eps[0].name, ":", row7(src0[0]).tolist())
print("action of item 0 equals the source row:", ok)
assert ok

png = np.asarray(Image.open(eps[0] / "camera-1" / f"{src0[0]['timestamp']}.png").convert("RGB"))
img = (item["observation.images.camera"] * 255).round().to(torch.uint8).permute(1, 2, 0).numpy()
print("image of item 0 equals the source frame:", bool((img == png).all()))
assert (img == png).all()
meta0 = json.loads((eps[0] / "episode.json").read_text())
print("task of item 0:", repr(item["task"]), "== episode.json sentence:", item["task"] == meta0["sentence"])
assert item["task"] == meta0["sentence"]

# Every row of every exported episode, and the episode boundaries.
n = 0
actions = []
for e in range(ds.num_episodes):
    src = rows(eps[e])
    for i, r in enumerate(src):
        it = ds[n]
        assert it["episode_index"].item() == e and it["frame_index"].item() == i, (e, i)
        assert torch.equal(it["action"], row7(r)), (e, i)
        assert torch.equal(it["observation.state"], row7(src[max(i - 1, 0)])), (e, i)
        actions.append(it["action"].numpy())
        n += 1
assert n == len(ds)
print(f"all {n} actions equal the source rows; states are the previous rows")

# meta/stats.json passes lerobot's own shape checks and matches the data.
from lerobot.datasets.compute_stats import aggregate_stats
aggregate_stats([ds.meta.stats])
a = np.stack(actions).astype(np.float64)
st = ds.meta.stats
assert np.allclose(st["action"]["mean"], a.mean(0)) and np.allclose(st["action"]["std"], a.std(0))
assert np.array_equal(st["action"]["min"], a.min(0)) and st["action"]["count"].tolist() == [n]
print("stats: action mean/std/min/count match the data; image stats shape",
      st["observation.images.camera"]["mean"].shape)

# What a policy's data loader does: action chunks over delta timestamps.
chunked = LeRobotDataset(repo_id="local/asor", root=root,
                         delta_timestamps={"action": [0.0, 0.1, 0.2, 0.3]})
batch = next(iter(torch.utils.data.DataLoader(chunked, batch_size=4)))
print("DataLoader batch with delta_timestamps:",
      {k: tuple(v.shape) for k, v in batch.items() if isinstance(v, torch.Tensor)})
print("OK")
EOF
