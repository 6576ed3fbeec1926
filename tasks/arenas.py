"""A planar arena whose global MJCF settings match dm_control.suite's models.

composer's base arena (``composer/arena.xml``) differs from the suite XMLs in ways that silently
change the physics (see docs/tasks.md, "Parity fixes"):

- it compiles angles in radians while the suite XMLs are written in degrees;
- it uses an elliptic friction cone and 5 noslip iterations (the suite: pyramidal, none);
- its visual settings conflict with the suite's on attach.

``PlanarArena`` undoes all of these and adds the floor plane with the friction the suite floor
gets from its model's defaults. For the Gym robots (tasks/robots.py) the floor takes the Gym
floor's compiled contact parameters instead (``floor_contact``), and the arena compiles angles in
the robot XML's unit (``angle``: Gym's half_cheetah.xml is written in radians).
"""

from __future__ import annotations

from dm_control import composer

# Friction the suite floor inherits from each model's defaults (cheetah and hopper: MuJoCo's
# default; walker: its top-level <default><geom friction=".7 .1 .1"/>).
SUITE_FLOOR_FRICTION = {
    "cheetah": (1.0, 0.005, 0.0001),
    "walker": (0.7, 0.1, 0.1),
    "hopper": (1.0, 0.005, 0.0001),
    "point": (1.0, 0.005, 0.0001),
}


class PlanarArena(composer.Arena):
    """Empty arena with a floor plane and the suite's solver options."""

    def _build(self, name="arena", floor_friction=(1.0, 0.005, 0.0001), floor_size=(100, 2, 0.5),
               angle="degree", floor_contact=None):
        super()._build(name=name)
        root = self._mjcf_root
        # The suite XMLs are written in degrees and mjcf does not convert angles on attach.
        # Everything built in this package uses quaternions/fromto, so either unit is safe for
        # it; the attached robot's XML decides.
        root.compiler.angle = angle
        root.option.cone = "pyramidal"
        root.option.noslip_iterations = 0
        root.option.noslip_tolerance = None
        # Avoid the <visual> attribute conflicts with the suite's common/visual.xml.
        for child in list(root.visual.all_children()):
            child.remove()
        root.asset.add(
            "texture", name="skybox", type="skybox", builtin="gradient", rgb1=".4 .6 .8",
            rgb2="0 0 0", width=800, height=800, mark="random", markrgb="1 1 1",
        )
        root.asset.add(
            "texture", name="grid", type="2d", builtin="checker", rgb1=".1 .2 .3",
            rgb2=".2 .3 .4", width=300, height=300, mark="edge", markrgb=".2 .3 .4",
        )
        root.asset.add(
            "material", name="grid", texture="grid", texrepeat="1 1", texuniform="true",
            reflectance=".2",
        )
        self._floor = root.worldbody.add(
            "geom", name="floor", type="plane", size=floor_size, material="grid",
            friction=floor_friction, contype=1, conaffinity=1, condim=3,
        )
        if floor_contact:  # e.g. robots.gym_floor_contact(spec): friction, solref, solimp, ...
            for key, value in floor_contact.items():
                setattr(self._floor, key, value)
        root.worldbody.add("light", name="top_light", pos=(0, 0, 4), dir=(0, 0, -1),
                           directional="true")

    @property
    def floor(self):
        return self._floor
