# @package _global_
# Table 2 (He & Hu): the three stages — I the hand-model module alone (the MANO prior), II the generator (prior + GCN
# deformation, end to end), III generator + multi-source critic — each tested: one run gives every row.
#   python -m handpose.train +experiment=table2/stages            # the embedded benchmark (budget=cpu)
#   python -m handpose.train +experiment=table2/stages budget=paper data=stb data.root=/data/STB hand_model.path=...
defaults:
  - override /rules: paper
stages: [prior, generator, adversarial]
reuse_stages: true   # a stage trained before with the same config (and code) is reused, not retrained
