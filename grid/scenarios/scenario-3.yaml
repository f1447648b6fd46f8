name: scenario-3
description: >
  Limited measurements: as scenario 1 with the power measurements of 14 loads
  removed, which leaves the feeder unobservable for WLS.
sigma_per_max_error: 3
pmu:
  voltage: {max_error: 0.01, max_error_angle_rad: 0.01}
  current: {max_error: 0.01, max_error_angle_rad: 0.01}
loads:
  smart_meter: {max_error: 0.02, loads: []}
  pseudo: {max_error: 0.30}
  removed: [S2b, S6c, S11a, S17c, S22b, S29a, S38b, S45a, S56b, S69a, S80b, S87b, S96b, S111a]
zero_injection: {max_error: 1.0e-5}
