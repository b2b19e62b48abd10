#!/usr/bin/env bash
# BabyAI main jobs on a GPU host: LEVELS (default GoToSeq SynthSeq BossLevel) in
# parallel, seed SEED, preset PRESET (default babyai), 5 environment workers each;
# results tarred into $OUT/babyai.tgz, logs as $OUT/<level>.log. Needs the wheels of
# ../shared/tools/device-wheels.sh plus minigrid's in .whl/ (carried).
set -u
pip install -q --no-deps .whl/*.whl 2>&1 | grep -v -i warn | tail -2
export PYTHONPATH=$PWD RECAPA_DEMO_CACHE=/tmp/demos XLA_PYTHON_CLIENT_MEM_FRACTION=0.25
python -c "import jax, flax; print('jax', jax.__version__, 'flax', flax.__version__, jax.devices())"
for L in ${LEVELS:-GoToSeq SynthSeq BossLevel}; do
  timeout "${LIMIT_S:-540}" python -m experiments.train_babyai --preset "${PRESET:-babyai}" \
    --level "BabyAI-$L-v0" --seed "${SEED:-0}" --set env.num_workers=5 --quiet \
    --out "/tmp/res/$L" ${EXTRA:-} > "$OUT/$L.log" 2>&1 &
done
wait
tar czf "$OUT/babyai.tgz" -C /tmp res
