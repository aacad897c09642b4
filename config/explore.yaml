# The shipped default design of `explore`: every *our choice* reading that can flip one
# of the paper's claims (docs/MODEL.md), each at the default (listed first) and its
# alternatives. A configuration is one level of every parameter; the design is their full
# product (576 configurations; the units an algorithm does not read are shared, so it
# runs 522 algorithm-studies).
iteration_unit: [move, round]
coop_pool: [neighbor_pairs, own_pair]
coop_schedule: [turns, joint]
combine: [mean, sum]
epsilon_schedule: [constant, linear]
sensing_radius: [100, 50, 150]
step_length: [10, 5, 20]
neighbor_range: [.inf, 75]
