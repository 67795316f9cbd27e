# A hundred emulated AmigoBots in a generated, minimally and infinitesimally rigid formation
# (fleet.generate: a triangulated grid built by Henneberg type-1 steps, 2n - 3 = 197 edges).
# Robot ids 1..100; each starts within 1.5 cm per axis of its place in the desired shape, heading
# theta_id(0) + U(-0.1, 0.1) rad, so Assumption 1 holds. Run it with grouped agents:
#   fleet-controller --config configs/grid100.yaml --robots-per-agent 25
name: grid100
fleet_id: grid100
duration_s: 60.0
rate_hz: 10.0

formation:
  generate: triangulated_grid   # or henneberg (random, seeded; edge lengths spacing * [0.8, 1.2])
  n: 100
  spacing: 1.5                  # desired distance of every edge [m]
  seed: 0                       # position (and, for henneberg, shape) draws
  perturbation: 0.015           # largest initial offset per axis [m] (default 1 % of spacing)
  heading_offset: 0.1           # largest |theta_i(0) - theta_id(0)| [rad]

robot_model: amigobot

reference_velocity: ["0.1", "0.1*cos(0.1*t)"]

controller:
  law: fixed_time_ppc
  fixed_time_ppc:
    k: 1.0
    k1w: 1.0
    k2w: 0.1
    sensing_range: 5.0
    safe_distance: 0.6
    mu: 0.12
    theta_max: 1.5707963267948966
    beta: {initial: 1.0, final: 0.1, rate: 0.025}
    beta_theta: {initial: 1.0, final: 0.1, rate: 0.03}

# Perfect links (no network block). With the lab's Wi-Fi (configs/lab.yaml: 10 +- 5 ms, 1 %
# loss both ways) the paper's law does not keep its bounds on this formation for every seed:
# fleet-sim --mode sampled over 60 s broke them for network seeds 1 and 3 (seed 2 held), and
# delay alone or loss alone did not (seed 1). Try it with fleet-stress before a lab run.

runtime:
  startup_timeout_s: 60.0

logging:
  mcap: logs/{name}-{stamp}.mcap
