"""Nominal trajectories (differential flatness), MotionPrimitive and libraries."""

from drake_funnels.primitives.base import MotionPrimitive, PrimitiveLibrary

__all__ = ["MotionPrimitive", "PrimitiveLibrary"]
