# Wi-Fi link profile "wifi-typical": a shared office/lab cell with other traffic.
# Same numbers as emulator/link.py PROFILES["wifi-typical"]; use it with `network: {profile: wifi-typical}`
# or paste this block into a run configuration.
# Source: engineering assumption consistent with commonly reported indoor WLAN ping round trips of
# ~20 ms with several ms of jitter under load, and ~1 % residual loss after 802.11 MAC retries.
# Delays in ms (one way, per direction); jitter is a standard deviation; loss is a fraction.
network:
  downlink: {delay_ms: 10.0, jitter_ms: 5.0, distribution: normal, loss: 0.01}   # controller -> robot
  uplink:   {delay_ms: 10.0, jitter_ms: 5.0, distribution: normal, loss: 0.01}   # robot -> controller
  seed: 1
