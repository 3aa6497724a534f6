"""Refinement to the Cramér–Rao bound: the Levenberg–Marquardt solver for arrow-shaped normal
equations, the single-camera problem and its covariance, the focal profile, the joint
multi-camera problem, and the bound itself."""

from .crlb import CramerRao as CramerRao
from .crlb import crlb as crlb
