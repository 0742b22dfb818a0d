#!/bin/bash
# Ablation budget x3: reference (Mamba) and LSTM critics, 48 min each, two at once as `react reproduce` ran the 16-min ablations.
cd /work/main && . scripts/env.sh
B=/work/exp21/react-learner
common="train --in-process --preset small --speeds 15 --seed 1 --envs 2 --episodes 100000 --updates 20 --baseline-ticks 1000 --interaction-ticks 4096 --exploration pink --minutes 48 --target-entropy -3.8326 --offset-exploration 1 --mean-actor --advantage-head"
( $B $common --out /work/exp21/reference > /work/exp21/reference.log 2>&1; echo "rc=$?" >> /work/exp21/reference.log ) &
( $B $common --critic lstm --out /work/exp21/lstm > /work/exp21/lstm.log 2>&1; echo "rc=$?" >> /work/exp21/lstm.log ) &
wait
$B evaluate --model v1 --policy reference48=/work/exp21/reference/policy.safetensors --policy lstm48=/work/exp21/lstm/policy.safetensors --policy reference16=/work/main/results/ablations/reference/policy.safetensors --policy lstm16=/work/main/results/ablations/lstm/policy.safetensors --baselines /work/main/results/baselines/tuned.toml --speeds 15 --seconds 600 --repeats 3 --out /work/exp21/evaluate > /work/exp21/evaluate.log 2>&1
echo "evaluate rc=$?" >> /work/exp21/evaluate.log
