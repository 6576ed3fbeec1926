#!/bin/bash
# usage: lane.sh prec:seed ...   (cheetah_goal SMERL, 50k steps, R_SAC=1e6: the gate stays shut)
cd /work/main
for item in "$@"; do
  prec=${item%%:*}; seed=${item##*:}
  bf=False; [ "$prec" = bf16 ] && bf=True
  dir=/work/curves50k/cheetah_goal-$prec-s$seed
  resume=""; [ -e $dir/checkpoints/latest.pt ] && resume=--resume
  MUJOCO_GL=disable OMP_NUM_THREADS=1 .venv/bin/python -m launchers.train --task=cheetah_goal --method=smerl \
    --seed=$seed --workdir=$dir --config.total_steps=50000 --config.agent.r_sac=1000000 \
    --config.agent.bf16=$bf $resume >> /work/curves50k/logs/$prec-s$seed.log 2>&1
done
