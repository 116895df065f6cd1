"""Slot numbers and sizes shared by the contact kernels and :class:`ContactTerm`."""

RADIUS_FRACTION = 0.4  # default radius / lattice spacing (0.25 lets an offset block sink)
PARTICLE_CHUNK = 256  # particles a parallel worker takes at a time (dynamic schedule)
CONTACTS = 4  # contacts a particle has at most against an undeformed lattice within d = 0.8 a

# parameter vector slots
P_D, P_K, P_C, P_MU, P_M, P_H, P_BODIES, P_SELF, P_KT = range(9)
P_COUNT = 9
# the force kernel's coefficients in the model's dtype (``ContactTerm.fpar``): the P_* slots,
# then the constants its arithmetic needs in that dtype (a float64 literal would promote a
# float32 model's contact arithmetic to float64: 8-12 % of the force pass)
F_ZERO, F_ONE, F_TINY = P_COUNT, P_COUNT + 1, P_COUNT + 2
F_COUNT = P_COUNT + 3
# the pair list (a Verlet list): pairs within d (1 + SKIN) at a build; rebuilt when two bodies
# may have moved relative to each other by HALF_SKIN_MARGIN x the skin (a margin for rounding)
SKIN = 0.5
HALF_SKIN_MARGIN = 0.98
SLOTS = 8  # list slots per colliding particle allocated at first (grown when a build needs more)
# grid geometry slots (written by build_grid): lower corner, cell edge, cells per axis
G_LO, G_E, G_N = 0, 3, 4
G_COUNT = 7
