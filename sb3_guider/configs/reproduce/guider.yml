# guider reproduce --preset guider: the paper preset plus what makes GUIDER's knowledge reach the deployed robots.
# After Phase-1 training, the privileged simulator teacher (rollouts of every action in a copy of the true world)
# labels the states of the first seed's PGM-IQN policy in DAgger rounds (guider distill --teacher simulator); the
# PGM's safety head learns how likely each action leads to a collision, and GUIDER deploys its collision veto
# (an action whose predicted probability exceeds veto_threshold is taken out of the argmax). Table 3 then also has
# GUIDER (w/o veto), IQN + veto and Ada-IQN + veto. Phase 2 is the low-noise search (evolve.search: mix): the
# test's mix of conditions, two Phase-1 checkpoints, constants tuned by Optuna, finalists re-scored held-out.
# Everything else is the paper preset's, so the two tables stand side by side. Run it in pieces like the paper preset, e.g.
#   guider reproduce --preset guider --env maritime --stages distill train --seeds 0 1
#   guider reproduce --preset guider --env maritime --stages safety evolve evaluate report
name: guider
seeds: [0, 1, 2, 3, 4]
distill:
  snapshots: 20000
  epochs: 40
  behaviour: iapf
  seed: 0
train:
  algos: [iqn, pgm_iqn, ieqn]
  config: {maritime: ../train/iqn_maritime.yml, terrestrial: ../train/iqn_terrestrial.yml}
  timesteps: 7625000       # slot steps = 3 x 0.5 M joint world steps on 21 slots
  stage_steps: 500000
  n_slots: 21
  percentile: 90
  checkpoint_every: 500000
safety:
  snapshots: 60000         # labelled robot states per round (and a quarter as many held out), 3-12 robots
  rounds: 2                # DAgger rounds: round 1 collects under round 0's veto, trains on both (120,000 states)
  epochs: 30
  pos_weight: 5            # weight of a colliding (state, action) pair: 0.3-0.6 % of the pairs collide
  target: risk             # the safety head learns the share of continuations that collide, not only the doomed
                           # flags: +12.5 pp GUIDER TSR as Maritime's veto on 400 probe episodes (reports/guider/)
  alpha: 0.25              # CVaR level the behaviour acts on while its states are collected
  seed: 0
  checkpoint_seed: 0       # whose PGM-IQN states are labelled
  d_model: 32              # the PGM's default size: as good a veto as d64/2 layers (+6.2 pp TSR, 400 probe
  n_layers: 1              # episodes on Maritime) and inside the 0.2 ms decision-time target (reports/guider/)
  d_ff: 64
  veto_threshold: 0.5
  veto_penalty:            # the allowed actions ranked by Q - penalty (max Q - min Q) p: a robot turns away while
    maritime: 6            # the risk under the threshold still rises; probes of 400 episodes, against the hard veto:
    terrestrial: 2         # Maritime +8.5 pp TSR / -2.4 pp CR, Terrestrial +3.0 / -0.6 (reports/guider/)
evolve:                    # the low-noise search (guider risk-search search), not the paper's GA on one checkpoint
  search: mix
  checkpoint_seeds: [0, 1] # whose PGM-IQN plays every candidate (common random numbers across both)
  population: 8            # the constant, Ada's rule, five smooth families, then the hand-written seeds
  generations: 2           # the library, then one generation of offspring (each candidate costs about a minute)
  tuning_trials: 3         # Optuna (TPE) trials over each candidate's constants
  min_trials: 4            # seeds per (checkpoint, robot count): 2 x 10 x 4 = 80 episodes per candidate
  max_trials: 4
  heldout_trials: 6        # the finalists' re-score on fresh scenarios: 120 episodes each
  finalists: 3
  max_steps: 360
  seed: 0
  veto: true               # every candidate plays under the safety stage's veto, as GUIDER deploys the winner
evaluate:
  protocol: {maritime: ../eval/maritime.yml, terrestrial: ../eval/terrestrial.yml}
  trials: 100
  workers: 2
