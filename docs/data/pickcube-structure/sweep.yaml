# When does structure help? PickCube-v1 needs the gripper and, from 100 demos, a 20-step chunk
# (SFT 44 % in docs/RESULTS.md), where an AR(1) correlation along the chunk spans 20 steps instead of
# 5 (the task comes from the checkpoint). structrl against gaussian, each at its PushCube-v1 setting
# (sigma 0.2 in units of the demos' spread, actor lr 5e-6; experiments/pushcube-zscore.yaml), 3
# seeds, 200k env steps, lock-step collection (each seed's run repeatable). A C = 20 chunk transition
# is 4x the env steps of a C = 5 one, so an update takes 8 segments (4 a worker) of 32 chunks: 256
# chunk transitions, 4,800 env steps as run (PushCube's default: 3,840), 42 updates a run instead of
# 13. The structrl-equal-drift arm scales sigma so that the end-of-chunk drift matches
# (docs/RESULTS.md). Results: docs/RESULTS.md, "When does structure help? PickCube-v1 at C = 20".
# The checkpoint (committed, its README.md):
#   structrl demos --task PickCube-v1 --n 100 --workers 2
#   structrl sft --demos data/demos/PickCube-v1/pd_ee_delta_pose-n100-seed0 --chunk-size 20 \
#       --action-norm zscore --steps 5000 --out-dir runs/sft100-c20/PickCube-v1
#   structrl sweep --spec experiments/pickcube-structure.yaml
name: pickcube-structure
checkpoint: docs/data/checkpoints/sft100z-c20-PickCube-v1-seed0
train: {total_env_steps: 200000, eval_every: 4, eval_episodes: 20, tensorboard: false,
        ppo.actor_lr: 5.0e-6, segments_per_update: 8, collection: lockstep}
heldout: {episodes: 50, seed: 300000}
arms:
  - {method: gaussian, sigma: 0.2, label: gaussian, seeds: [0, 1, 2]}
  - {method: structrl, sigma: 0.2, label: structrl, seeds: [0, 1, 2]}
  # sigma 0.2 / 2.65: StructRL's end-of-chunk position drift at C = 20 equal to Gaussian's at 0.2
  - {method: structrl, sigma: 0.075, label: structrl-equal-drift, seeds: [0, 1, 2]}
compare:
  - [structrl, gaussian]
  - [structrl-equal-drift, gaussian]
  - [structrl-equal-drift, structrl]
