# Calibrated parameters, paper Table 2 (mm), values exactly as printed.
# The emulator uses this as the rig's true geometry by default.
name: published-calibration
source: "Wang et al., Table 2 (calibrated attachment points and string length offsets)"
legs:
  - {B_mm: [115.48, 47.31, 71.31], H_mm: [92.11, 63.65, 41.78], dL_mm: 1.49}
  - {B_mm: [-16.43, 128.18, 70.46], H_mm: [9.31, 114.63, 42.16], dL_mm: 0.65}
  - {B_mm: [-100.45, 79.93, 70.69], H_mm: [-103.85, 48.06, 41.49], dL_mm: 5.43}
  - {B_mm: [-100.82, -76.10, 71.96], H_mm: [-103.35, -48.84, 43.14], dL_mm: 4.05}
  - {B_mm: [-19.56, -124.92, 72.31], H_mm: [8.59, -114.24, 42.30], dL_mm: 5.63}
  - {B_mm: [117.71, -46.15, 75.75], H_mm: [94.38, -64.85, 45.04], dL_mm: 4.33}
