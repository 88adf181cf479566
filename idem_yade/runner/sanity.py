"""Physical sanity of a run's loading, checked before its first step (both engines).

Contract: :func:`check_loading` looks at a built scene and the run about to start and
refuses (ValueError naming the numbers and what forces it) or warns about a loading
that cannot give a meaningful result:

- a loading wall that moves more than :data:`MAX_WALL_STEP_FRACTION` of the smallest
  grain's diameter in one step (``top_velocity × dt``): the wall then jumps into or
  through grains between two contact evaluations (a wall at 1e6 m/s was 8 mm below
  the floor after 10 steps, at 3.4e8 N). ``allow_fast_wall=True``
  (``--allow-fast-wall``, ``allow_fast_wall=1``) runs it anyway;
- a travel of the loading wall (``target_displacement``, or ``steps × dt × top_velocity``
  for a fixed step count) at least the gap between the loading wall and the opposite
  one: the walls would cross. Refused; there is no flag, lower the travel;
- a run that would take more than :data:`LONG_RUN_SECONDS` (a day) of wall time, at the
  speed given or :data:`ASSUMED_SECONDS_PER_STEP` (faster than any run measured here,
  so the estimate is a lower bound): a warning with the step count and the estimate.
"""

from __future__ import annotations

import logging
import math

import numpy as np

__all__ = ["check_loading", "MAX_WALL_STEP_FRACTION", "LONG_RUN_SECONDS", "ASSUMED_SECONDS_PER_STEP"]

log = logging.getLogger(__name__)

#: Largest travel of the loading wall in one step, as a fraction of the smallest grain's
#: volume-equivalent diameter.
MAX_WALL_STEP_FRACTION = 0.05
#: Wall time (s) above which a run is warned about: a day.
LONG_RUN_SECONDS = 86400.0
#: Wall time per step assumed for the estimate (s): 20 µs, about 2.5 times faster than
#: the fastest run measured here (the 3-grain column in the standalone engine, about
#: 8,000 steps/s), so that a warning is never an overestimate.
ASSUMED_SECONDS_PER_STEP = 20e-6


def check_loading(setup, scene, n_steps, *, allow_fast_wall=False, seconds_per_step=None):
    """Refuse an impossible loading of ``scene`` and warn about a run longer than a day; returns the estimate (s).

    Parameters
    ----------
    setup : experiment setup
        Reads ``top_velocity`` (m/s), ``dt`` (s) and, except for an oedometer (its travel
        is set by its loading programme), ``target_displacement`` (m).
    scene : Scene
        The built scene: its grains (their ``equivalent_diameter``, m) and its loading
        walls (``top_wall``, ``bottom_wall``).
    n_steps : int or None
        The steps the run will take (a fixed count), or None: to the setup's target.
    allow_fast_wall : bool
        Run even if the wall moves more than :data:`MAX_WALL_STEP_FRACTION` of the
        smallest grain in a step.
    seconds_per_step : float or None
        Measured wall time per step; None: :data:`ASSUMED_SECONDS_PER_STEP`.

    Returns
    -------
    float
        The estimated wall time of the run, s (NaN when its step count is not known).
    """
    v = abs(float(setup.top_velocity))
    dt = float(setup.dt)
    diameters = [float(b.particle.equivalent_diameter) for b in scene.bodies.values()]
    if diameters and v > 0.0:
        d_min = min(diameters)
        step = v * dt
        if step > MAX_WALL_STEP_FRACTION * d_min and not allow_fast_wall:
            raise ValueError(
                f"the loading wall moves {step:.3g} m in one step (top_velocity {v:g} m/s × dt {dt:g} s), "
                f"{step / d_min:.3g} of the smallest grain ({d_min:.3g} m); more than {MAX_WALL_STEP_FRACTION:g} "
                f"of it, the wall jumps into or through grains between contact evaluations: lower top_velocity "
                f"or dt, or pass allow_fast_wall=True to run it anyway")
    oedometer = getattr(setup, "name", None) == "oedometer"
    if n_steps is None and not oedometer:
        travel = float(setup.target_displacement)
        how = f"target_displacement {travel:g} m"
    elif n_steps is not None:
        travel = n_steps * dt * v
        how = f"{n_steps:,} steps × dt {dt:g} s × top_velocity {v:g} m/s = {travel:.3g} m"
    else:
        travel = math.nan
    gap = _gap(scene)
    if not oedometer and math.isfinite(travel) and gap is not None and travel >= gap:
        raise ValueError(
            f"the loading wall would travel {how}, at least the {gap:.4g} m gap between it and the opposite wall: "
            "the walls would cross; lower target_displacement (or the step count)")
    steps = n_steps if n_steps is not None else (None if oedometer else int(math.ceil(travel / (v * dt))))
    if steps is None:
        return math.nan
    per_step = ASSUMED_SECONDS_PER_STEP if seconds_per_step is None else float(seconds_per_step)
    estimate = steps * per_step
    if estimate > LONG_RUN_SECONDS:
        log.warning("this run takes %s steps: at least %.1f days of wall time at %.0f µs a step (%s); "
                    "a larger dt, a faster top_velocity within %g of the smallest grain a step, or --steps "
                    "shortens it", f"{steps:,}", estimate / 86400.0, per_step * 1e6,
                    "measured" if seconds_per_step is not None else "faster than any run measured here",
                    MAX_WALL_STEP_FRACTION)
    return estimate


def _gap(scene):
    """Distance (m) from the loading wall to the opposite one along the loading wall's normal, or None."""
    top, bottom = getattr(scene, "top_wall", None), getattr(scene, "bottom_wall", None)
    if top is None or bottom is None:
        return None
    t, b = scene.walls[top], scene.walls[bottom]
    n = np.asarray(t.normal, dtype=np.float64)
    return float(np.dot(np.asarray(b.point, dtype=np.float64) - np.asarray(t.point, dtype=np.float64), n))
