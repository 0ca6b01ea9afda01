# Designed attachment points, paper Table 1 (mm). B_i in the ring (base) frame, H_i in the helmet frame.
# dL_i (string length offsets) are zero by design.
name: designed
source: "Wang et al., Table 1 (designed Stewart platform attachment points)"
legs:
  - {B_mm: [121.39, 48.35, 73.67], H_mm: [96.99, 66.70, 42.06], dL_mm: 0.0}
  - {B_mm: [-18.82, 129.30, 73.67], H_mm: [9.27, 117.35, 42.06], dL_mm: 0.0}
  - {B_mm: [-102.56, 80.95, 73.67], H_mm: [-106.26, 50.64, 42.06], dL_mm: 0.0}
  - {B_mm: [-102.56, -80.95, 73.67], H_mm: [-106.26, -50.64, 42.06], dL_mm: 0.0}
  - {B_mm: [-18.82, -129.30, 73.67], H_mm: [9.27, -117.35, 42.06], dL_mm: 0.0}
  - {B_mm: [121.39, -48.35, 73.67], H_mm: [96.99, -66.70, 42.06], dL_mm: 0.0}
