# The reduced design of `scripts/reproduce` (the full one, config/explore.yaml, with
# `scripts/reproduce --explore-full`): issue 10's three readings of cooperative Q-learning
# and the two choices that flip most verdicts in the ablation, 2 levels each, defaults
# first (32 configurations, 34 algorithm-studies: the readings of cooperative do not
# change the other three algorithms).
iteration_unit: [move, round]
coop_pool: [neighbor_pairs, own_pair]
coop_schedule: [turns, joint]
combine: [mean, sum]
epsilon_schedule: [constant, linear]
