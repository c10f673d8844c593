# Real data in minutes: the six levels of level1-6, driven by the rule driver with
# personality over the whole alpha grid (policy "rule"), nothing trained. Each car's alpha
# sets its give-way margin, how long it holds its right of way and its cruise speed
# (training.bc_prior). `pemn-datagen build quick` writes datasets/quick with its report,
# dataset card and diversity figures.
extends: level1-6
name: quick

training:
  algorithms: []         # no learned population

generation:
  rule: true
  episodes_per_pair: {train: 25, val: 5, test: 10}
  # 5 test maps a level, each driven by all 36 rule pairs: 180 episodes beside 1,440 (+13 %)
  counterfactual: {scenes: 5, split: test}
