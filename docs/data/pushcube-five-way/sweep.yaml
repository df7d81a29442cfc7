# The paper's ablation b on PushCube-v1 from the 10-demo SFT checkpoint with z-scored actions: where
# the exploration noise goes (action space against in the chain) and whether it is structured. Each
# action-space method at its setting from experiments/pushcube-zscore.yaml (sigma 0.2 in units of
# the demos' spread: structrl 78 % against 56 % at 0.1, gaussian 58 % against 56 %; one seed each;
# structrl_rho_low takes structrl's), actor lr 5e-6 for all; the in-chain methods use their own
# noise scales and were not tuned separately. The same 200k-env-step budget for every run, 5 seeds
# for the two tuned methods and 3 for the others, run seed by seed. Held-out success on 50 episodes
# from seed 300000.
#   structrl sweep --spec experiments/pushcube-five-way.yaml
name: pushcube-five-way
checkpoint: docs/data/checkpoints/sft10z-PushCube-v1-seed0  # committed (its README.md)
train: {total_env_steps: 200000, eval_every: 5, eval_episodes: 20, tensorboard: false, ppo.actor_lr: 5.0e-6}
heldout: {episodes: 50, seed: 300000}
arms:
  - {method: gaussian, sigma: 0.2, label: gaussian, seeds: [0, 1, 2, 3, 4]}
  - {method: structrl, sigma: 0.2, label: structrl, seeds: [0, 1, 2, 3, 4]}
  - {method: structrl_rho_low, sigma: 0.2, label: structrl_rho_low, seeds: [0, 1, 2]}
  - {method: flow_sde, label: flow_sde, seeds: [0, 1, 2]}
  - {method: flow_sde_structured, label: flow_sde_structured, seeds: [0, 1, 2]}
  - {method: flow_noise, label: flow_noise, seeds: [0, 1, 2]}
# the report's tests: structure in the action space, its temporal correlation, structure in the
# chain, and where the noise goes (action space against the chain; the output against the chain)
compare:
  - [structrl, gaussian]
  - [structrl, structrl_rho_low]
  - [flow_sde_structured, flow_sde]
  - [gaussian, flow_sde]
  - [structrl, flow_noise]
