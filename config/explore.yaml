# The shipped default design of `explore`: every *our choice* reading that can flip one
# of the paper's claims (docs/MODEL.md), each at the default (first) and its alternatives.
# A configuration is one level of every parameter; the design is their full product.
combine: [mean, sum]
epsilon_schedule: [constant, linear]
sensing_radius: [100, 50, 150]
step_length: [10, 5, 20]
neighbor_range: [inf, 75]
