"""drake_funnels: provably robust motion planners from funnel libraries and PAC-Bayes bounds.

Public entry points: ``from drake_funnels import car`` (the paper's highway car).
"""

__version__ = "0.1.0"
