# Paper Table 2 (strings 1-6, values exactly as printed) plus two redundant strings (7, 8) proposed by
# `stringpose workspace --design --calibration paper-table2` (its defaults) with the separation term in the score
# (kinematics/redundant_design.py): string 7 as without the term, string 8 on the ring's mid-plane and the helmet's
# upper band. NOT every pair of strings is separable: no placement on top of Table 2 makes them so (strings 7 and 8
# look alike wherever Table 2's six are singular). Kept beside the shipped proposal (geometry-table2-plus-2.yaml)
# for the comparison in docs/redundant-strings.md ("Which pairs one reading tells apart"); dL of strings 7 and 8
# is 0 until a calibration measures it.
name: table2-plus-2-separation
source: "Wang et al., Table 2 (strings 1-6) + stringpose workspace --design with separation (strings 7, 8)"
legs:
  - {B_mm: [115.48, 47.31, 71.31], H_mm: [92.11, 63.65, 41.78], dL_mm: 1.49}
  - {B_mm: [-16.43, 128.18, 70.46], H_mm: [9.31, 114.63, 42.16], dL_mm: 0.65}
  - {B_mm: [-100.45, 79.93, 70.69], H_mm: [-103.85, 48.06, 41.49], dL_mm: 5.43}
  - {B_mm: [-100.82, -76.10, 71.96], H_mm: [-103.35, -48.84, 43.14], dL_mm: 4.05}
  - {B_mm: [-19.56, -124.92, 72.31], H_mm: [8.59, -114.24, 42.30], dL_mm: 5.63}
  - {B_mm: [117.71, -46.15, 75.75], H_mm: [94.38, -64.85, 45.04], dL_mm: 4.33}
  - {B_mm: [-109.93, 63.47, -75.75], H_mm: [-80.70, 80.70, -45.04], dL_mm: 0.0}
  - {B_mm: [-63.47, -109.93, 0.00], H_mm: [-57.07, -98.84, 45.04], dL_mm: 0.0}
