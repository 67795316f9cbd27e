# Section VI of the paper: three AmigoBots driven from a laptop over Wi-Fi at 10 Hz.
name: lab-triangle
fleet_id: lab
duration_s: 65.0
rate_hz: 10.0

robots:
  - {id: 1, pose: [0.95, 0.6, 0.0]}
  - {id: 2, pose: [0.0, 0.0, 0.0]}
  - {id: 3, pose: [0.75, -0.5, 0.0]}

robot_model: amigobot

formation:
  edges: [[1, 2], [1, 3], [2, 3]]
  distances: [1.0, 1.0, 1.0]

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
  distance_baseline:
    k: 2.0
    kw: 3.0

# The lab's Wi-Fi: see configs/wifi-typical.yaml for where the numbers come from.
network:
  downlink: {delay_ms: 10, jitter_ms: 5, loss: 0.01}
  uplink: {delay_ms: 10, jitter_ms: 5, loss: 0.01}
  seed: 1

logging:
  mcap: logs/{name}-{stamp}.mcap
