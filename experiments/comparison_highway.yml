# The paper's Table 1 on a real env where capacity binds: the driving suite (highway, intersection, racetrack, merge,
# roundabout; 5 Hz decisions), MoDeC against the four baselines, with MoDeC's full net and random modules as
# reference columns (they share MoDeC's trial), on one seed.
# python -m sb3_modec compare experiments/comparison_highway.yml --output comparisons/comparison_highway
#
# Scale: sized for the 2-core machine, not the paper's. ../shared/STACK-NOTES.md: MoDeC 4 x 4 x 128 after
# 15000 / 4000 / 2000 steps (17 min alone) learns highway, where random modules at K = 2 get 0% against pi_ms's 100%
# (capacity binds there), and merge at the full mask only; the other scenarios stay at 0% at this budget. Every
# method trains the same 21000 env steps, its full-capacity pass at about the multiply-adds of MoDeC's 4 x 4 x 128
# actor (292,224 MACs on this env): DS-Net's and RL-AA's widest actor [368, 368, 368] (about 290K), D2NN's modules
# 128 wide (292,480), DRNet's nodes 132 wide (291,720); the zoo's driving-suite entries (50000 steps, width 256) would
# take about 2 h per trial here. D2NN and DRNet train one condition each, target 4 (a pass of about 4 / 16 of the full
# net): 5 trials, 2 at a time, about 20-25 min each (their target-16 trials would add a round of about 25 min: add
# 16 to targets and rerun, the runner trains only those). One simulated board: the evaluation calibrates each adaptive
# method in its own episodes (230 samples per K: about 3700 env steps per method and device, at 20-40 env steps/s)
# and runs 30 episodes (6 per scenario) per cell. Results: docs/results/comparison_highway.md.
env: sb3_modec/HighwaySuite-v0
n_timesteps: 21000
seeds: [0]
devices: [orin]  # simulated; the host rows need a quiet machine
budgets: derived
num_budgets: 3
episodes: 30
reference: MoDeC
methods:
  MoDeC:
    algo: modec
    config: ../zoo_configs/modec.yml
    hyperparams: &modec
      pretrain_steps: 15000
      joint_steps: 4000
      distill_steps: 2000
      policy_kwargs: "dict(module_width=128, net_arch=[256, 256])"
  MoDeC (full net): {algo: modec, config: ../zoo_configs/modec.yml, hyperparams: *modec, selector: full}
  MoDeC (random modules): {algo: modec, config: ../zoo_configs/modec.yml, hyperparams: *modec, selector: random}
  DS-Net:
    algo: dsnet
    config: ../zoo_configs/dsnet.yml
    hyperparams: {policy_kwargs: "dict(actor_arch=[368, 368, 368], net_arch=[256, 256])"}
  RL-AA:
    algo: rlaa
    config: ../zoo_configs/rlaa.yml
    hyperparams: {policy_kwargs: "dict(actor_arch=[368, 368, 368], net_arch=[256, 256])"}
  D2NN:
    algo: d2nn
    config: ../zoo_configs/d2nn.yml
    targets: [4]
    hyperparams: {policy_kwargs: "dict(module_width=128, net_arch=[256, 256])"}
  DRNet:
    algo: drnet
    config: ../zoo_configs/drnet.yml
    targets: [4]
    hyperparams: {policy_kwargs: "dict(node_width=132, net_arch=[256, 256])"}
