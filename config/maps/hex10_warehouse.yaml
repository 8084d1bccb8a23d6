# The hex10_warehouse preset's map (tools/make_warehouse_map.py writes it).
image: hex10_warehouse.pgm
mode: trinary
resolution: 1.0
origin:
- -70.0
- -140.0
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.25
