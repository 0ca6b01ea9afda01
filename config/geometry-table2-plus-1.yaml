# Paper Table 2 (strings 1-6, values exactly as printed) plus string 7 of the proposal in geometry-table2-plus-2.yaml
# (the ring's mid-plane to the helmet's upper band): a rig of seven strings. Seven strings detect a faulty string
# (the lengths disagree) but cannot name it -- leaving one of seven out leaves six, which always fit -- so a fault
# makes the samples invalid (INCONSISTENT) instead of being excluded. dL of string 7 is 0 until a calibration
# measures it. Figures: docs/redundant-strings.md.
name: table2-plus-1
source: "Wang et al., Table 2 (strings 1-6) + stringpose workspace --design (string 7)"
legs:
  - {B_mm: [115.48, 47.31, 71.31], H_mm: [92.11, 63.65, 41.78], dL_mm: 1.49}
  - {B_mm: [-16.43, 128.18, 70.46], H_mm: [9.31, 114.63, 42.16], dL_mm: 0.65}
  - {B_mm: [-100.45, 79.93, 70.69], H_mm: [-103.85, 48.06, 41.49], dL_mm: 5.43}
  - {B_mm: [-100.82, -76.10, 71.96], H_mm: [-103.35, -48.84, 43.14], dL_mm: 4.05}
  - {B_mm: [-19.56, -124.92, 72.31], H_mm: [8.59, -114.24, 42.30], dL_mm: 5.63}
  - {B_mm: [117.71, -46.15, 75.75], H_mm: [94.38, -64.85, 45.04], dL_mm: 4.33}
  - {B_mm: [126.93, 0.00, 0.00], H_mm: [114.13, 0.00, 45.04], dL_mm: 0.0}
