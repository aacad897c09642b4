# The paper's values (Section 3.1) and our documented choices (docs/MODEL.md),
# for every boxpush node:  --ros-args --params-file config/paper.yaml
/**:
  ros__parameters:
    arena_width: 1000.0  # paper: arena extent along x
    arena_height: 700.0  # paper: arena extent along y
    box_length: 120.0  # paper: box size along its own x-axis
    box_width: 80.0  # paper: box size along its own y-axis
    start_x: 0.0  # paper: episode start: box centre x (the paper's 'origin')
    start_y: 0.0  # paper: episode start: box centre y
    start_phi_deg: 0.0  # our choice: episode start: box heading, degrees CCW from +x
    n_obstacles: 6  # paper: number of obstacle discs (Fig. 3a shows 6)
    obstacle_radius: 10.0  # paper: obstacle disc radius
    obstacle_x_min: 100.0  # paper: obstacle centres: lower x bound
    obstacle_x_max: 700.0  # paper: obstacle centres: upper x bound
    obstacle_y_min: 100.0  # paper: obstacle centres: lower y bound
    obstacle_y_max: 600.0  # paper: obstacle centres: upper y bound
    goal_x: 800.0  # paper: goal centre x
    goal_y: 700.0  # paper: goal centre y
    goal_radius: 30.0  # paper: goal radius; reached when the box centre is within it
    step_length: 10.0  # our choice: l: translation of actions 1-4
    rotation_step_deg: 10.0  # our choice: dAlpha: rotation of actions 5-6, degrees
    sensing_radius: 100.0  # our choice: R_s: radius of each robot's sensing disc
    team_contacts: "-60.0,0.0;0.0,-40.0;0.0,40.0"  # our choice: contact points of the 3-robot team in the box frame (--set team_contacts='x,y;x,y;x,y')
    single_contact: "-60.0,0.0"  # our choice: contact point of the single robot in the box frame (--set single_contact='x,y')
    w1: 0.7  # paper: weight of R_distance
    w2: 0.05  # paper: weight of R_rotation
    w3: 0.25  # paper: weight of R_obstacle
    c_d: 0.9  # paper: C_d: scale of R_distance
    rotation_offset: 0.9  # paper: R_rotation = cos(dphi) - rotation_offset
    r_free: 1.0  # paper: R_obstacle without collision
    r_collision: -9.0  # paper: R_obstacle on collision
    alpha: 0.3  # paper: learning rate
    gamma: 0.4  # paper: discount factor (the paper's beta/gamma)
    epsilon: 0.3  # paper: probability of a uniformly random action
    epsilon_schedule: "constant"  # our choice: epsilon over training episodes: constant, or linear from epsilon to epsilon_final
    epsilon_final: 0.0  # our choice: last training episode's epsilon when linear
    omega: 0.3  # paper: cooperative weight of the robot's own Q-value
    coop_normalize: true  # our choice: cooperative step averages neighbours (1/|N_i|); false = the paper's literal sum
    neighbor_range: .inf  # our choice: detection range between contact points for cooperative neighbours (inf = every robot on the box)
    coop_reset_each_episode: true  # our choice: forget neighbours' latest (s, a) at each episode start
    combine: "mean"  # our choice: joint move of separate/shared: mean or sum of the robots' action effects
    terminal_at_goal: true  # our choice: the goal transition's TD target is r alone
    episodes: 80  # paper: training episodes per run
    max_iterations: 2000  # paper: iteration cap per episode
    greedy_eval: true  # our choice: run one greedy (epsilon = 0) episode after training
    eval_learn: false  # our choice: whether the greedy evaluation episode also learns
