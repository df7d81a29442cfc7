# When does structure help? PickCube-v1 needs the gripper and, from 100 demos, a 20-step chunk
# (SFT 44 % in docs/RESULTS.md), where an AR(1) correlation along the chunk spans 20 steps instead of
# 5 (the task comes from the checkpoint). structrl against gaussian, each at its PushCube-v1 setting (sigma 0.2 in units of the demos'
# spread, experiments/pushcube-zscore.yaml), 3 seeds, 200k env steps.
# The checkpoint:
#   structrl demos --task PickCube-v1 --n 100
#   structrl sft --demos data/demos/PickCube-v1/pd_ee_delta_pose-n100-seed0 --chunk-size 20 \
#       --action-norm zscore --steps 5000 --out-dir runs/sft100-c20/PickCube-v1
#   structrl sweep --spec experiments/pickcube-structure.yaml
# (on `epyc-2c` the demos took 1.4 min and the SFT ran at 2.3 steps/s, about 36 min for 5000 steps)
name: pickcube-structure
checkpoint: runs/sft100-c20/PickCube-v1/checkpoints/latest
train: {total_env_steps: 200000, eval_every: 4, eval_episodes: 20, tensorboard: false,
        ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
arms:
  - {method: gaussian, sigma: 0.2, label: gaussian, seeds: [0, 1, 2]}
  - {method: structrl, sigma: 0.2, label: structrl, seeds: [0, 1, 2]}
