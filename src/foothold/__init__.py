"""foothold: adaptive foothold selection for a hexapod robot walking on rough terrain.

Implements D. Belter, "Adaptive Foothold Selection for a Hexapod Robot Walking on Rough
Terrain" (robot Ragno): terrain grid maps -> feature maps K1..K4 -> batched stance trials in
MuJoCo MJX / MuJoCo C -> cell means -> evolved polynomial decision surface -> foothold scorer.
"""

__version__ = "0.1.0"
