# Wi-Fi link profile "wifi-congested": a contended cell (many stations, interference).
# Same numbers as emulator/link.py PROFILES["wifi-congested"]; use it with
# `network: {profile: wifi-congested}` or paste this block into a run configuration.
# Source: engineering assumption consistent with commonly reported behaviour of congested WLANs:
# queueing gives tens of ms of delay with a heavy tail (Pareto, mean 40 ms, std 25 ms), and losses
# come in bursts when retry limits are hit during interference: Gilbert-Elliott (netem gemodel) with a
# 5 % mean loss rate in bursts of 1/r = 4 packets on average (p is derived from loss and r), plus a
# few duplicates from lost link-layer ACKs.
# Delays in ms (one way, per direction); jitter is a standard deviation; probabilities are fractions.
network:
  downlink:   # controller -> robot
    delay_ms: 40.0
    jitter_ms: 25.0
    distribution: pareto
    loss_model: gilbert_elliott
    loss: 0.05
    r: 0.25
    duplicate: 0.002
  uplink:     # robot -> controller
    delay_ms: 40.0
    jitter_ms: 25.0
    distribution: pareto
    loss_model: gilbert_elliott
    loss: 0.05
    r: 0.25
    duplicate: 0.002
  seed: 1
