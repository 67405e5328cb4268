# SPDX-License-Identifier: Apache-2.0
"""Closed-form contact-time scales of a material and a shape (host, float64): the Rayleigh time step and the
Hertz contact duration. Pure formulas: this module imports nothing from sqwarp, so the config layer
(:mod:`sqwarp.config`, which bounds ``time.dt`` by them) and the model (:meth:`sqwarp.model.Model.rayleigh_time_step`)
both use it without importing each other."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any


def rayleigh_time(shape, material: Mapping[str, Any]) -> float:
    """Rayleigh time step of one shape (smallest semi-axis as R) [s] (LIGGGHTS; docs/references.md, [D5]).

    Args:
        shape: An object with semi-axes ``a``, ``b``, ``c`` [m] (a :class:`~sqwarp.shapes.Superquadric`).
        material: ``youngs_modulus`` [Pa], ``poisson_ratio`` [-] and ``density`` [kg/m^3].
    """
    G = material["youngs_modulus"] / (2.0 * (1.0 + material["poisson_ratio"]))
    nu = material["poisson_ratio"]
    R = min(shape.a, shape.b, shape.c)
    return math.pi * R * math.sqrt(material["density"] / G) / (0.1631 * nu + 0.8766)


def hertz_duration(shape, material: Mapping[str, Any], v: float = 1.0) -> float:
    """Elastic Hertz contact duration [s] of two equal particles at approach speed v [m/s] with the stiffest
    contact radius the clamp allows, R* = r_max r_v / 2 (t_c = 2.868 (m*^2 / (R* E*^2 v))^(1/5)).

    Args:
        shape: An object with ``volume`` [m^3] and ``equivalent_radius`` [m].
        material: ``youngs_modulus``, ``poisson_ratio``, ``density`` and ``curvature_radius_max``.
    """
    E_star = material["youngs_modulus"] / (2.0 * (1.0 - material["poisson_ratio"] ** 2))
    m_star = 0.5 * material["density"] * shape.volume
    r_star = 0.5 * material["curvature_radius_max"] * shape.equivalent_radius
    return 2.868 * (m_star**2 / (r_star * E_star**2 * v)) ** 0.2


__all__ = ["hertz_duration", "rayleigh_time"]
