name: scenario-2
description: >
  As scenario 1 with noisier pseudo loads: PMU voltage and branch-current phasors at the PMU buses,
  pseudo P/Q at every load (50% maximum error) and zero injections at every bus
  without a load.
sigma_per_max_error: 3
pmu:
  voltage: {max_error: 0.01, max_error_angle_rad: 0.01}
  current: {max_error: 0.01, max_error_angle_rad: 0.01}
loads:
  smart_meter: {max_error: 0.02, loads: []}
  pseudo: {max_error: 0.50}
  removed: []
zero_injection: {max_error: 1.0e-5}
