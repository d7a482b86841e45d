# rl-zoo3 hyperparameters for DS-Net (python train.py --algo dsnet --env <id>; train.py adds -conf this file).
# One slimmable model serves every budget: the gate reads K from the observation's "budget" entry, drawn uniformly
# from 1..16 per episode by BudgetWrapper (the same env_wrapper chain and n_timesteps as zoo_configs/modec.yml, so
# the methods compare at equal env steps). actor_arch sets the full width: [736, 736, 736] (the default) has about
# the multiply-adds of MoDeC's 4 x 4 x 256 net, [200, 200, 200] those of its 4 x 4 x 64 net (the toy entry).
# gate_tolerance (default 0.05: the gate's target is the narrowest feasible width whose action is that close to the
# largest width's, DS-Net's "narrowest sub-network that is still right") is 0 in the toy entry: every width succeeds
# on the toy env, so with a tolerance the gate picked the narrowest width at every K
# (docs/results/budgeted_choices_toy.md) and the table could not show how DS-Net uses a budget; with 0 its target is
# the widest feasible width, as MoDeC runs its K modules.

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
  sandwich_random_widths: 2
  gate_tolerance: 0.0
  policy_kwargs: "dict(actor_arch=[200, 200, 200], net_arch=[128, 128])"

# Meta-World and driving-suite entries: the budgets and SAC settings of zoo_configs/modec.yml's entries.
sb3_modec/MetaWorld-MT3-v0:
  <<: *default
  n_timesteps: !!float 6e4
  learning_starts: 5000
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  policy_kwargs: "dict(net_arch=[256, 256])"

sb3_modec/MetaWorld-MT10-v0:
  <<: *default
  n_timesteps: !!float 6e4
  learning_starts: 10000
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.99
  policy_kwargs: "dict(net_arch=[256, 256])"

sb3_modec/HighwaySuite-v0:
  <<: *default
  n_timesteps: !!float 5e4
  learning_starts: 1000
  learning_rate: !!float 3e-4
  batch_size: 256
  gamma: 0.95
  policy_kwargs: "dict(net_arch=[256, 256])"
