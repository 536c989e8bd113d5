# @package _global_
# The whole pipeline on tiny data in well under a minute (used by the tests): budget=smoke with CSV logs only.
# Combine it with other experiments as a list, smoke first: `'+experiment=[smoke,table3/fc_critic]'` (or use
# `budget=smoke` with the other experiment).
defaults:
  - override /budget: smoke
  - override /logger: csv
