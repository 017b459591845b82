# cr_opt.config.OptConfig defaults (a flat mapping of its fields; compose with Hydra as `opt: default`)
degree: 5                 # Radau collocation degree
elements_per_step: 5      # finite elements per RL step
Ts_bar: 3.0               # s, fixed RL-step duration of the single-car stages; joint-stage initial guess
Ts_bounds: [0.5, 10.0]    # s, bounds on the shared Ts (or each step time) of the joint stage
step_time: per_step       # per_step: one time per grid step, shared by the cars (free in the OBCA and joint stages) | shared: the paper's one Ts
guided_retry: [1.5, 2.0]  # Ts_bar factors to retry a car whose guided stage fails ([] = never)
shrink: 0.5               # m, inward shrink of the strategy-guided squares
d_min: 0.05               # m, minimum clearance
clearance_margin: 0.01    # m, the NLPs ask d_min + this at their points (room for dips between them)
tight_margin: 0.1         # m, blocks between columns too where a warm start is within d_min + this
cost: paper               # paper: delta^2 + v^2 omega^2 + a^2 + 1 | authors: a^2 + v^2 omega^2 + delta^2, + T^2
final: paper              # paper: Table 1 box (goal back cell, heading +- final_heading_tol) | authors
final_heading_tol: 0.3141592653589793   # rad, pi/10
final_heading_fixed: false  # authors' final condition only: fix the goal heading
linear_solver: mumps      # mumps | spral
mu_strategy: adaptive     # adaptive | monotone
tol: 0.01                 # IPOPT tol (the authors'); constr_viol_tol stays tight for d_min
constr_viol_tol: 0.0001
warm_mu_min: 1.0e-6       # floor on IPOPT's mu in the joint stage's warm-started re-solves; null = IPOPT's
max_iter: 1000
mumps_mem_percent: 20     # MUMPS workspace above its estimate, %; IPOPT doubles it when short (its default 1000 cost 17 % of a joint solve)
pair_margin: 1.5          # m, car-car blocks only where the warm start is closer; null = all pairs
active_set: true          # exact dense check after the joint solve, add violated points, re-solve
active_set_rounds: 5
obca_refine_rounds: 1     # exact-check re-solves of a converged single-car OBCA stage (0: none)
obca_refine_max_iter: 400  # IPOPT iterations of such a re-solve; past them it has failed (null = max_iter)
obca_refine_restart: false  # where that re-solve fails: true, the car is solved once more from its start path; false, its try has failed (its retries start from its steps chained)
obca_cut_limit: 0.5  # m: a car that the last exact-check re-solve leaves deeper inside an obstacle has failed its try (null: accepted)
obca_reach: false  # a trust region in the single-car OBCA stage: the body moves less than its distance to the nearest obstacle without blocks (measured, off)
obca_reach_rounds: 4  # re-solves of a car that ends on its trust region or too close to an obstacle
joint_multipliers: false   # start the joint stage from the OBCA multipliers too (measured: slower)
obca_retry: true          # retry a failed OBCA car with the guided_retry steps it has not tried
step_chain: true          # those retries start from the car's steps solved one after another (hard bounds)
step_check: 0.25          # m: a step that must cut deeper into an obstacle even alone and slowly is named, the solve stops (null: off)
dual_reg: 0.0             # weight of ||duals||^2 in the OCP objectives
dual_norm_min: 0.9        # lower bound on the OBCA dual norms in the OCPs (keeps gradients where bodies overlap)
soft_obca: 0.0            # > 0: elastic distance bounds in the single-car OBCA stages, with this penalty
soft_joint: 0.0           # > 0: elastic distance bounds in the joint stage, with this penalty
joint_retry: true         # a failed joint stage is tried again from the sequential stage's trajectories
sequential: false         # before the joint stage, each car in turn keeps clear of the cars solved before it
joint_window: null        # per_step: a horizon over joint_window + joint_overlap steps is solved a window at a time, keeping this many steps of each (e.g. 8); null = whole horizon
joint_overlap: 3          # grid steps solved past each window's kept ones, to warm-start the next
obstacle_margin: 0.75     # m, static blocks only where the warm start is closer; null = all
obstacle_corridor: 0.75   # m, a car whose OBCA solve failed: retried with the obstacles near its strategy too; null = off
refine_points: 16        # uniform block points per element the exact check finds violated
static_columns: null       # static blocks at this many collocation points of each element (null = all); the exact check adds the rest
joint_hessian: exact      # exact | limited-memory (IPOPT's L-BFGS) in the joint stage (measured: slower)
static_form: halfplane_fixed  # joint stage's car-obstacle blocks: obca (duals) | halfplane_fixed (beyond a supporting line, no duals) | halfplane (its direction free)
obca_form: obca           # the single-car OBCA stages' car-obstacle blocks, out of the same forms (halfplane: no duals; measured, not kept)
static_fallback: [halfplane, obca]  # where the joint stage fails with static_form's blocks: solved again with each of these in turn, from the same start (null = none)
joint_slow_iteration: 100  # ms per iteration per 1000 variables: a joint solve slower over 3 iterations is stopped as failed (null = no watch; the fallback form is never watched)
obca_slow_iteration: 30  # the same watch on the single-car OBCA solves (null = none)
joint_handover_iter: 150  # IPOPT iterations of a joint solve in the first form, where a fallback follows; past them the next form takes over (null = max_iter)
halfplane_corners: 1.0    # m, half-plane terms keep only the body corners this near the nearest (null = all four)
halfplane_refits: 0       # halfplane_fixed: re-solves of a clean joint solution with its own directions
halfplane_margin: null    # m, half-plane blocks: the joint stage also takes every obstacle this near a warm start (null = obstacle_margin only)
interval_gap: 0.6         # element units: blocks at consecutive points this close share one direction (null: every point alone)
interval_split: false     # an interval no shared direction clears at a warm start (its ends clear) becomes single points
dense_check_points: 10    # samples per finite element in the exact check
dt: 0.05                  # s, resample step of the output trajectories
time_limit: 300.0         # s for the whole solve (null: none); at the limit it stops and keeps its best
workers: null             # processes for the pieces run side by side (the cars' single-car stages; the joint stage's static forms, raced); null = every CPU, 1 = one process
isolate_above: 2000       # problems with more variables: IPOPT in a child process, killed just after the time limit (0 = all); null = never
print_level: 0            # IPOPT print level
ipopt: {}                 # extra IPOPT options, e.g. {mumps_pivtol: 1.0e-4}
