# The paper's Table 1 on the driving suite (highway, intersection, racetrack, merge, roundabout; 5 Hz decisions) at
# about twice the training of comparison_highway.yml: MoDeC against the four baselines, with MoDeC's full net and
# random modules as reference columns (they share MoDeC's trial).
# python -m sb3_modec compare experiments/comparison_highway_40k.yml --output comparisons/comparison_highway_40k
#
# Scale: sized for one session of the 2-core machine, not the paper's. comparison_highway.yml (21000 steps, one seed)
# left every method at 17-33% success and showed no capacity binding: only highway and merge learned. This file trains
# every method 40000 env steps (MoDeC 28000 / 8000 / 4000, the same 71 / 19 / 10% split), with the same actors of
# about 292K multiply-adds per full pass (see comparison_highway.yml), D2NN and DRNet at target 4: 5 trials, 2 at a
# time (MoDeC 1091 s, DS-Net 1665 s on this machine). One simulated board (orin), 3 budgets derived from MoDeC's
# calibration, 30 episodes (6 per scenario) per cell.
# Run in session 2026-12-24 until 2 of its 5 trials had finished (MoDeC, DS-Net), then stopped: MoDeC's per-scenario
# table (docs/results/highway_capacity_probe.md) showed that capacity does not bind at this width, so its table would
# tie. A rerun of the command trains only the 3 trials left. Results, once evaluated: docs/results/comparison_highway.md.
env: sb3_modec/HighwaySuite-v0
n_timesteps: 40000
seeds: [0]  # a second seed adds a round of 5 trials: add 1 and rerun, the runner trains only those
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
      pretrain_steps: 28000
      joint_steps: 8000
      distill_steps: 4000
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
