"""Scenes shared by the YADE helper scripts and the pytest side (importable by both)."""

import numpy as np

from idem_yade.experiments.setups import ThreeParticleSetup

#: Initial velocities (m/s) and angular velocities (rad/s) of the three grains of
#: :func:`kicked_three_particle`, so that grain–grain, grain–wall and frictional
#: contacts start within a few hundred steps.
KICKS = (
    ((1.0, -0.8, -3.0), (2.0e3, -1.0e3, 3.0e3)),  # bottom grain onto the bottom wall
    ((-0.8, 1.0, -6.0), (-3.0e3, 2.0e3, 1.0e3)),  # middle grain onto the bottom one
    ((0.5, 0.6, 3.0), (1.0e3, 3.0e3, -2.0e3)),  # top grain against the top wall coming down
)


def kicked_three_particle(grain_voxels=16, dt=5e-9, **overrides):
    """The paper's three-particle scene, coarse, with the grains thrown at each other and at the walls
    (placed touching, not seated: the kicks move them anyway)."""
    kw = dict(seating=False)
    kw.update(overrides)
    setup = ThreeParticleSetup(grain_voxels=grain_voxels, dt=dt, breakage=False, **kw)
    scene = setup.build()
    for (vel, angvel), sid in zip(KICKS, sorted(scene.bodies)):
        body = scene.bodies[sid]
        body.vel = np.array(vel, dtype=float)
        body.angvel = np.array(angvel, dtype=float)
    return setup, scene


def trapped_setup(**overrides):
    """A 12-voxel sphere between the plates whose minimum fragment (0.7 mm as a length,
    81 % of it) leaves no two pieces to cut: once it fails (σ_B = 20 MPa) it is comminuted
    (``fines="vanish"``, the default: it leaves the mechanics; ``fines="bodies"`` keeps it as fine bodies)."""
    from idem_yade.experiments.setups import SingleSphereSetup

    kw = dict(grain_voxels=12, strength=20e6, min_fragment_size=0.7e-3, output_every=1000, vtk_every=10**6,
              fines="vanish")
    kw.update(overrides)
    return SingleSphereSetup(**kw)
def squeezed_chip(dt=5e-8, travel=6e-6, speed=1.0, dt_mode="adaptive"):
    """A fragment-sized grain (0.125 mm, 8 voxels of the paper's 48-voxel grain) between two
    plates, the top one coming down at ``speed``; no damping, no gravity, μ = 0.4.

    With an upper bound ``dt`` of 50 ns its contacts need a step of a few ns: the adaptive
    time step has to come down. Returns ``(scene, n_steps_hint)``.
    """
    from idem_yade.mechanics.scene import Material, Scene
    from idem_yade.particles import grains
    from idem_yade.particles.particle import ImageParticle

    chip = ImageParticle.from_mask(grains.angular_grain(8, angularity=0.6, seed=3), 0.75e-3 / 48, density=2650.0)
    scene = Scene(material=Material(mu=0.4), dt=dt, damping=0.0, dt_mode=dt_mode)
    z_lo, z_hi = chip.nodes[:, 2].min(), chip.nodes[:, 2].max()
    scene.add_wall((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))
    scene.add_body(chip, pos=(0.0, 0.0, 1e-9 - z_lo), meta={"parent": -1, "original": 0})
    scene.add_wall((0.0, 0.0, z_hi - z_lo + 2e-9), (0.0, 0.0, -1.0), velocity=(0.0, 0.0, -speed))
    return scene
