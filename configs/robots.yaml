# Team of omnidirectional robots: a leader (index 0) heading for a target and
# three followers holding a triangle around it, past three disc obstacles.
# Paper: "System Dynamics" and "Simulation Settings" (multi-robot setup).
# Units: m, rad, s, rad/s.  Sections map onto dataclasses:
#   system -> corwa_crown.scenarios.robots.system.RobotTeamConfig (the "name" key picks the registry entry)
# Load with corwa_crown.scenarios.robots.system.load_robots_config("configs/robots.yaml").
system:
  name: robots
  n_robots: 4               # leader + 3 followers
  dt: 0.05                  # forward-Euler period
  n_steps: 600              # 30 s episodes
  wheel_radius: 0.02        # r (R_i = r I_3 turns rad/s into rim m/s)
  wheel_distance: 0.2       # L
  u_max: 40.0               # |u_k| <= u_max [rad/s] per wheel
  v_max: 1.0                # wheel-induced translational speed clipped to this [m/s]
  sensing_radius: 2.0       # R_c: neighbours within this centre distance
  max_neighbours: 2         # M - 1 slots (Top-(M-1) nearest); the paper does not give M
  interaction_gain: 0.05    # k_i of the interaction drift f_i [m/s per neighbour] (not given in the paper)
  interaction_eps: 0.05     # eps_i of f_i [m] (not given in the paper)
  pad_state: [0.0, 0.0, 0.0]  # constant in empty slots
  communicable: null        # null: everyone may talk to everyone; else one list of indices per robot
  target: [20.0, 0.0]       # leader's goal p_1*
  formation_offsets:        # follower k's goal = leader + offset
    - [-1.0, 1.0]
    - [-1.0, -1.0]
    - [-2.0, 0.0]
  obstacles:
    - {centre: [6.0, 1.0], radius: 1.0}
    - {centre: [10.0, -1.5], radius: 1.2}
    - {centre: [14.0, 1.0], radius: 1.1}
  start: [0.0, 0.0]         # leader's nominal start; followers start at start + offset
  initial_spread: 0.2       # initial boxes: +- this around each start position
  initial_heading: [-0.1, 0.1]
  goal_tolerance: 0.5       # goal boxes: +- this around each equilibrium position
  goal_heading_tolerance: 0.3
  operating:                # X_i, the same for every robot
    x: [-4.0, 24.0]
    y: [-5.0, 5.0]
    theta: [-3.141592653589793, 3.141592653589793]
  nominal:                  # artificial potential fields (paper's gains; k_heading, d_floor ours)
    k_target: 0.8
    k_form: 0.8
    k_obs: 6.0
    k_agent: 1.2
    d_obs: 2.5
    d_agent: 0.1
    k_cpl: 0.1
    eps_cpl: 0.1
    k_heading: 1.0
    d_floor: 0.02
    compensate_drift: true
# Verification budgets of `corwa demo robots` / tools/robots_ablation.py (issue 17) ->
# corwa_crown.scenarios.robots.demo.RobotBudgetsConfig.  The box budgets (bounded boxes per
# query) decide the verdicts, the same on a quiet or a busy machine; the *_s values are
# wall-clock safety caps only, generous on purpose, listed in report.json "budgets" when
# they stop anything.  Sized from measured box counts of this query set (all but the pair
# queries do not depend on the trained encoder: every variant verifies the same functions):
#   barrier_decrease  122,114 boxes (mu_c > 0), 92,493 (noncoop, mu_c = 0)
#   every other non-pair query 5 .. 20,207 boxes (lyap_reach_n2 20,207; lyap_follower1_n2 12,413;
#                     lyap_reach_n1 7,967; barrier_unsafe 1,082; barrier_safe 314)
#   pair queries (issue 16, through the learned neighbour push, up to 4 extra splits per call,
#                     slot l's r in |r|_inf < rho_free = 0.41 m): pair_n2_s0_leader 67k - 91k,
#                     pair_n1_s0_leader 41k - 50k, the rest <= 24k (mlp / deepsets / gnn, seed 0);
#                     pair_far (policy-free, every twist) 35,501.  On the older 0.52 m square:
#                     186k - 201k and 71k - 81k, and over 3 training seeds every pair query
#                     stayed under 400k
#   default `corwa demo robots` with these budgets: 117 / 117 unsat (32 per encoder, 21 noncoop),
#                     7 - 8.5 min wall on 2 cores, two worker processes, quiet machine (load
#                     about 1); the same verdicts and box counts at load 1-3 (measured on the
#                     0.52 m square)
budgets:
  default:
    max_boxes: 60000
    barrier_max_boxes: 400000
    pair_max_boxes: 400000
    query_timeout_s: 600.0
    barrier_timeout_s: 1800.0
    budget_per_variant_s: 3600.0
  quick:                    # CI smoke run: small budgets (most Lyapunov queries end 'unknown')
    max_boxes: 2048
    barrier_max_boxes: 2048
    pair_max_boxes: null
    query_timeout_s: 120.0
    barrier_timeout_s: 300.0
    budget_per_variant_s: 1200.0
