"""Outward rounding of the interval tape's fast products and sums.

A correctly rounded product or sum ``r`` differs from the exact value by at most half an ulp,
``<= 2^-53 |r|`` (plus 2^-1075 for subnormals); moving each end outward by ``WIDEN_REL |r| +
WIDEN_ABS`` (``2^-51 |r| + 1e-300``, the move itself rounded to nearest) therefore encloses the
exact value. The numpy duals (``funnels/error_dynamics/dual.py``) and their compiled program
(``funnels/arithmetic/dual_kernel.py``) both widen by these constants.
"""

#: Relative outward move of each end of a product or sum.
WIDEN_REL = 2.0**-51
#: Absolute outward move of each end (covers the subnormal range).
WIDEN_ABS = 1e-300
