#!/usr/bin/env bash
# Train the shipped default model (silica_core/weights/default) from nothing, stage by stage, the way
# it was made: synthetic data, VAE + 4000 U-Net steps, resumed to 11000, then a fine-tune on three
# times the segmentation scenes. About 2.5 hours on 2 CPU cores; every stage resumes if interrupted.
#
#   scripts/train_default.sh            # data, training, evaluation into runs/
#   scripts/train_default.sh --ship     # ...then copy the result into silica_core/weights/default
#
# Then write the figures: python bench/training_report.py (bench/results/training_default.json).
set -euo pipefail
cd "$(dirname "$0")/.."

synth() {  # synth OUT ARGS...: render a split unless it is already complete
    local out=$1; shift
    [ -f "$out/dataset.json" ] || silica synth "$out" --workers 2 "$@"
}
synth runs/data/seg    --split train --count 2000
synth runs/data/seg2   --split train --start 2000 --count 4000
synth runs/data/depth  --split depth --count 1000 --no-glass
synth runs/data/depth2 --split depth --start 1000 --count 1000 --no-glass
synth runs/data/val    --split val   --count 64
synth runs/data/test   --split test  --count 200

# stages 1-2: the VAE (250 steps, then frozen) and 2000 U-Net steps; then resumed to 4000, which
# restarts the cosine over 4000 steps from step 2000 (how the shipped model was made)
silica train --config configs/train_tiny_cpu.json
silica train --config configs/train_tiny_cpu.json --steps 4000
# stage 3: a copy resumed to 11000 steps (same peak lr, the cosine stretched to 11000)
[ -d runs/default_long ] || cp -r runs/default runs/default_long
silica train --config configs/train_tiny_cpu.json --out runs/default_long --steps 11000
# stage 4: fine-tune from the stage-3 model (VAE frozen) on all 6000 + 2000 pairs
silica train --config configs/train_default_finetune_cpu.json

silica eval runs/data/test cleargrasp --model runs/default_xl/model --out runs/eval/xl

if [ "${1:-}" = "--ship" ]; then
    python -c "from silica_core.training.train import ship; ship('runs/default_xl/model', 'silica_core/weights/default', \
card=open('silica_core/weights/default/MODEL_CARD.md').read())"
fi
