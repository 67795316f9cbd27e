# Wi-Fi link profile "wifi-good": an idle 802.11n/ac cell, robot near the access point.
# Same numbers as emulator/link.py PROFILES["wifi-good"]; use it with `network: {profile: wifi-good}`
# or paste this block into a run configuration.
# Source: engineering assumption consistent with commonly reported ping round trips of 2-5 ms
# on an idle indoor WLAN, i.e. ~2 ms one way with ~1 ms spread; loss negligible.
# Delays in ms (one way, per direction); jitter is a standard deviation.
network:
  downlink: {delay_ms: 2.0, jitter_ms: 1.0, distribution: normal, loss: 0.0}   # controller -> robot
  uplink:   {delay_ms: 2.0, jitter_ms: 1.0, distribution: normal, loss: 0.0}   # robot -> controller
  seed: 1
