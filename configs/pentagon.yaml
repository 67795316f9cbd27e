# Section V of the paper: five unicycles, a regular pentagon braced by seven edges.
# Side sqrt(2(1 - cos(2 pi/5))) = 1.1755705 m, diagonal sqrt(2(1 + cos(pi/5))) = 1.9021130 m.
name: pentagon
fleet_id: pentagon
duration_s: 10.0
rate_hz: 10.0

robots:
  - {id: 1, pose: [-0.8049, 0.6951, 0.5235987755982988]}    # theta = pi/6
  - {id: 2, pose: [-1.4941, -0.3340, 0.5235987755982988]}   # pi/6
  - {id: 3, pose: [-0.4940, -0.7153, 0.0]}
  - {id: 4, pose: [1.6028, -0.2060, 2.792526803190927]}     # 8 pi/9
  - {id: 5, pose: [1.8808, 1.2388, -3.141592653589793]}     # -pi

robot_model: ideal

formation:
  edges: [[1, 2], [1, 3], [1, 4], [1, 5], [2, 3], [3, 4], [4, 5]]
  distances: [1.1755705045849463, 1.902113032590307, 1.902113032590307, 1.1755705045849463,
              1.1755705045849463, 1.1755705045849463, 1.1755705045849463]

reference_velocity: ["1", "cos(t)"]

controller:
  law: fixed_time_ppc
  fixed_time_ppc:
    k: 3.0
    k1w: 1.0
    k2w: 1.0
    sensing_range: 5.0
    safe_distance: 0.6
    mu: 0.12
    theta_max: 1.5707963267948966
    beta: {initial: 1.0, final: 0.05, rate: 0.6}
    beta_theta: {initial: 1.0, final: 0.05, rate: 0.6}
  distance_baseline:
    k: 2.0
    kw: 3.0

logging:
  mcap: logs/{name}-{stamp}.mcap
