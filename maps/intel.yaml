image: intel.pgm
mode: trinary
resolution: 0.05
origin: [-11.7, -26.7, 0.0]
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
