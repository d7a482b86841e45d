# rl-zoo3 hyperparameters for RL-AA (python train.py --algo rlaa --env <id>; train.py adds -conf this file).
# One model serves every budget: the high-level policy reads K from the observation's "budget" entry, drawn
# uniformly from 1..16 per episode by BudgetWrapper (the same env_wrapper chain and n_timesteps as
# zoo_configs/modec.yml, so the methods compare at equal env steps). actor_arch sets the largest actor: [736, 736, 736]
# (the default) has about the multiply-adds of MoDeC's 4 x 4 x 256 net, [200, 200, 200] those of its 4 x 4 x 64 net
# (the toy entry); the smaller actors follow from budget_fractions (default 1/16, 1/8, 1/4, 1/2, 1).
# cost_weight is in return units per full-cost pass: about 1-3% of a typical step's reward (toy and driving suite
# rewards are ~0.3-1 per step, Meta-World's up to 10). Not tuned. The toy entry sets it to 0: every actor, down to
# the smallest, succeeds on the toy env, so any cost term made the high-level policy pick one of the two smallest
# actors at every K (docs/results/budgeted_choices_toy.md), and the table could not show how RL-AA uses a budget;
# with 0 it picks the actor of highest Q within the budget (the budget is enforced by the mask), as MoDeC runs its K
# modules.

default: &default
  policy: 'MultiInputPolicy'
  env_wrapper:
    - sb3_modec.common.wrappers.SuccessInfoWrapper
    - sb3_modec.common.wrappers.MultiTaskWrapper
    - sb3_modec.common.wrappers.BudgetWrapper:
        num_modules: 16

sb3_modec/ToyReach-v0:
  <<: *default
  n_timesteps: !!float 8e3
  learning_starts: 500
  learning_rate: !!float 1e-3
  cost_weight: 0.0
  policy_kwargs: "dict(actor_arch=[200, 200, 200], net_arch=[128, 128])"

# Meta-World and driving-suite entries: the budgets and SAC settings of zoo_configs/modec.yml's entries.
sb3_modec/MetaWorld-MT3-v0:
  <<: *default
  n_timesteps: !!float 6e4
  learning_starts: 5000
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  cost_weight: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"

sb3_modec/MetaWorld-MT10-v0:
  <<: *default
  n_timesteps: !!float 6e4
  learning_starts: 10000
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  cost_weight: 0.1
  policy_kwargs: "dict(net_arch=[256, 256])"

sb3_modec/HighwaySuite-v0:
  <<: *default
  n_timesteps: !!float 5e4
  learning_starts: 1000
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.95
  cost_weight: 0.01
  policy_kwargs: "dict(net_arch=[256, 256])"
