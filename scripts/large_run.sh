#!/usr/bin/env bash
# The large budget on the embedded benchmark, resumable: the world, checkpoints, stores and evaluation records
# live outside the work tree (CM2_LARGE_WORK, default ~/.cache/cm2-habitat/large); the report goes to
# results/large/. Every stage resumes where it stopped (the trainer from its resume point, evaluations per
# episode), so rerunning this after a kill carries on.
#   bash scripts/large_run.sh                      # everything (days on 2 CPU cores; see results/large/README.md)
#   bash scripts/large_run.sh --only cm2_gt        # one row and what it needs
#   bash scripts/large_run.sh --save-carry         # carry the trainings, the segmenter, the eval records now
# A training (or an evaluated split) whose work folder is behind results/large/carry starts from the state (the
# episode records) kept there (experiments.carry, docs/robustness.md); a running one saves there every 30 min
# (--carry-every-min) and when it ends.
set -euo pipefail
cd "$(dirname "$0")/.."
WORK="${CM2_LARGE_WORK:-$HOME/.cache/cm2-habitat/large}"
bash scripts/setup_env.sh >/dev/null
mkdir -p "$WORK"
if [ "${1:-}" = "--save-carry" ]; then
    exec .venv/bin/python -m experiments.carry --work "$WORK/work" --data-root "$WORK/data" --carry results/large/carry
fi
exec .venv/bin/python -m experiments.run --budget large --data-root "$WORK/data" --work "$WORK/work" \
    --out results/large --carry results/large/carry "$@"
