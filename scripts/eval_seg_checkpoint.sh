#!/bin/bash
# Segmentation figures of one Mask R-CNN weights file on every held-out set, for the ship-or-not
# decision of issue 32 (docs/RESULTS.md, "The long run"):
#
#     scripts/eval_seg_checkpoint.sh W.pt TAG [THREADS]      # writes runs/seg_eval/TAG_<set>.json
#
# The sets: the shared real frames (in full: detect's masks too), the rendered validation piles and
# packed scenes (train-split instances), the unseen-object sets, the household test split, and our
# test split (data/eval_test_*: held-out instances of our classes; a run can gain on validation and
# lose here). A set that is not on this machine is skipped with a line saying so.
set -u
W=${1:?usage: scripts/eval_seg_checkpoint.sh WEIGHTS TAG [THREADS]}
TAG=${2:?usage: scripts/eval_seg_checkpoint.sh WEIGHTS TAG [THREADS]}
TH=${3:-1}
cd "$(dirname "$0")/.."
MRGPD=${MRGPD:-.venv/bin/mrgpd}
HOUSEHOLD=../shared/objects/household/objects.yaml
mkdir -p runs/seg_eval
run() {  # NAME FLAGS... -- SETS...
  local name=$1; shift
  local flags=(); while [ "$1" != "--" ]; do flags+=("$1"); shift; done; shift
  for s in "$@"; do
    [ -d "$s" ] || { echo "skipped $name: no $s"; return 0; }
  done
  OMP_NUM_THREADS=$TH "$MRGPD" evaluate "$@" "${flags[@]}" --json "runs/seg_eval/${TAG}_$name.json" \
    --set segmentation.weights="$W" --set runtime.threads="$TH" > "runs/seg_eval/${TAG}_$name.log" 2>&1 \
    || echo "failed $name: see runs/seg_eval/${TAG}_$name.log"
}
run frames -- ../shared/real/frames
for s in seg_val_pile seg_val_packed seg_unseen_pile seg_unseen_packed; do
  run "$s" --segmentation-only -- "data/$s"
done
run household --segmentation-only --set sim.object_set=$HOUSEHOLD -- data/household_test_packed data/household_test_pile
run eval_test --segmentation-only -- data/eval_test_packed data/eval_test_pile
# One line per set: class AP50 / class accuracy / agnostic AP50 / precision / recall (and detect's masks).
.venv/bin/python - "$TAG" <<'PY'
import glob, json, sys
tag = sys.argv[1]
for f in sorted(glob.glob(f"runs/seg_eval/{tag}_*.json")):
    doc = json.load(open(f))
    s, d = doc.get("segmentation") or {}, doc.get("detect_segmentation") or {}
    keys = ("mask_ap50", "class_accuracy", "agnostic_mask_ap50", "agnostic_precision", "agnostic_recall")
    line = " / ".join(f"{s[k]:.3f}" if isinstance(s.get(k), float) else "-" for k in keys)
    if d:
        line += f"; detect's masks {d.get('agnostic_precision', 0):.3f} / {d.get('agnostic_recall', 0):.3f}"
    print(f"{f[len('runs/seg_eval/') + len(tag) + 1:-5]:<20} {line}")
PY
echo "evaluated $TAG at $(date)"
