image: intel.pgm
mode: trinary
resolution: 0.05
origin: [-11.700000000000001, -26.700000000000003, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
