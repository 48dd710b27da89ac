# The paper's TABLE 2 (Long et al., VLM-MPC): aggregated MPC parameters of the eight
# (rain, night, intersection) scenario cells, as published. The authors derived it from 50
# unseeded random draws per scene on a straight-line simulation, with a statistics script that
# had a stale-variable bug (SPEC §6); `vlmmpc build-memory` derives a memory from data instead.
# Note the paper lists the columns as rain, intersection, night; here each cell names its keys.
name: paper_table2
source: "Long et al., VLM-MPC, TABLE 2 (published values)"
dataset: "nuScenes, 303 scenes (per the paper)"
cells:
  - {rain: false, intersection: false, night: false, N: 9, Q: 1, R: 1.68, Q_h: 2.75, v_d: 6.44, h_d: 2.60}
  - {rain: false, intersection: false, night: true,  N: 9, Q: 1, R: 1.68, Q_h: 1.99, v_d: 5.09, h_d: 2.55}
  - {rain: false, intersection: true,  night: false, N: 9, Q: 1, R: 1.68, Q_h: 2.75, v_d: 6.44, h_d: 2.60}
  - {rain: false, intersection: true,  night: true,  N: 9, Q: 1, R: 1.15, Q_h: 1.99, v_d: 5.09, h_d: 2.55}
  - {rain: true,  intersection: false, night: false, N: 9, Q: 1, R: 1.15, Q_h: 1.99, v_d: 5.09, h_d: 2.55}
  - {rain: true,  intersection: false, night: true,  N: 9, Q: 1, R: 1.68, Q_h: 2.75, v_d: 6.44, h_d: 2.60}
  - {rain: true,  intersection: true,  night: false, N: 9, Q: 1, R: 1.68, Q_h: 2.75, v_d: 6.44, h_d: 2.60}
  - {rain: true,  intersection: true,  night: true,  N: 9, Q: 1, R: 1.68, Q_h: 1.99, v_d: 5.09, h_d: 2.55}
