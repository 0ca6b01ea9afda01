# Paper Table 2 (strings 1-6, values exactly as printed) plus two redundant strings (7, 8) proposed by
# `stringpose workspace --design` (kinematics/redundant_design.py) on the ring's inner surface and the helmet:
# chosen for conditioning (every pose of the 15 mm / 15 deg workspace clears the NEAR_SINGULAR gate with all
# eight strings), protection against hidden faults, fault identifiability (every six of the eight fix the pose
# where the geometry allows) and uniqueness, with lengths inside the encoder window, at least 5 mm between any
# two strings everywhere, and no deeper into the helmet's attachment band than the six strings run.
# dL of strings 7 and 8 is 0 until a calibration measures it. Figures: docs/redundant-strings.md.
name: table2-plus-2
source: "Wang et al., Table 2 (strings 1-6) + stringpose workspace --design (strings 7, 8)"
legs:
  - {B_mm: [115.48, 47.31, 71.31], H_mm: [92.11, 63.65, 41.78], dL_mm: 1.49}
  - {B_mm: [-16.43, 128.18, 70.46], H_mm: [9.31, 114.63, 42.16], dL_mm: 0.65}
  - {B_mm: [-100.45, 79.93, 70.69], H_mm: [-103.85, 48.06, 41.49], dL_mm: 5.43}
  - {B_mm: [-100.82, -76.10, 71.96], H_mm: [-103.35, -48.84, 43.14], dL_mm: 4.05}
  - {B_mm: [-19.56, -124.92, 72.31], H_mm: [8.59, -114.24, 42.30], dL_mm: 5.63}
  - {B_mm: [117.71, -46.15, 75.75], H_mm: [94.38, -64.85, 45.04], dL_mm: 4.33}
  - {B_mm: [126.93, 0.00, 0.00], H_mm: [114.13, 0.00, 45.04], dL_mm: 0.0}
  - {B_mm: [-126.93, 0.00, -75.75], H_mm: [-114.13, 0.00, -45.04], dL_mm: 0.0}
