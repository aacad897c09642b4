# The reduced design of `scripts/reproduce` (the full one: config/explore.yaml with
# `scripts/reproduce --explore-full`): the readings that flip most verdicts, 2 levels each.
combine: [mean, sum]
epsilon_schedule: [constant, linear]
neighbor_range: [inf, 75]
