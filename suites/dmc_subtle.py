r"""DMC-Subtle (paper §4): five DMC tasks whose task-critical object is shrunk.

The paper's benchmark for small, task-relevant objects: the ball and string of ball_in_cup, the
pole of cartpole, the target of finger turn and of reacher, the target and the mass of
point_mass. ``suites.dmc.DMCEnv`` builds these tasks through ``load_subtle``; the names are listed in
``envs.TASKS["dmc_subtle"]``.
"""

from __future__ import annotations

# DMC-Subtle (paper §4): name -> (domain, dm_control task, XML edits, task attribute edits).
# An XML edit is (XPath, attribute, value). The edited XML is compiled afresh, so where MuJoCo
# derives mass and inertia from the geometry they follow the new sizes (the density-defined
# ball becomes 12³ times lighter; the pole keeps its 0.1 kg but its inertia shrinks), as in the
# paper's runs. Reacher and finger write the target size into the model at each episode start
# from a task attribute, so that attribute is changed (it also sets their success tolerance).
SUBTLE_TASKS: dict[str, tuple[str, str, tuple, dict]] = {
    "ball_in_cup_catch_subtle": ("ball_in_cup", "catch", (
        (".//geom[@name='ball']", "size", 0.025 / 12),  # ball radius 0.025 -> 0.002083
        (".//tendon/spatial[@name='string']", "width", 0.003 / 12)), {}),  # 0.003 -> 0.00025
    "cartpole_swingup_subtle": ("cartpole", "swingup", (  # pole radius 0.045 -> 0.00225
        (".//default/default[@class='pole']/geom", "size", 0.045 / 20),), {}),
    "finger_turn_subtle": ("finger", "turn_hard", (), {"_target_radius": 0.03 / 2}),
    "point_mass_subtle": ("point_mass", "easy", (  # 0.015 -> 0.0025 and 0.01 -> 0.001667
        (".//geom[@name='target']", "size", 0.015 / 6),
        (".//geom[@name='pointmass']", "size", 0.01 / 6)), {}),
    "reacher_subtle": ("reacher", "hard", (), {"_target_size": 0.015 / 3}),
}


def edit_xml(xml, edits) -> str:
    """Return the MJCF ``xml`` (str or bytes) with each (XPath, attribute, value) edit applied.

    Raises:
        ValueError: an XPath matches no element (the dm_control XML changed).
    """
    from lxml import etree

    root = etree.fromstring(xml.encode() if isinstance(xml, str) else xml)
    for path, attribute, value in edits:
        element = root.find(path)
        if element is None:
            raise ValueError(f"no element {path} in the MJCF model: the DMC-Subtle edits need "
                             "updating for this dm_control version")
        element.set(attribute, repr(float(value)))
    return etree.tostring(root, encoding="unicode")


def load_subtle(suite, name: str, seed: int):
    """dm_control's task object (arguments, seeded random state, control timestep, time limit
    as ``suite.load`` builds them) on the physics compiled from the edited XML of the domain
    (with its assets); returns (environment, domain)."""
    from dm_control.rl import control

    domain, task_name, xml_edits, task_attrs = SUBTLE_TASKS[name]
    env = suite.load(domain, task_name, task_kwargs={"random": seed})
    if xml_edits:
        module = getattr(suite, domain)
        xml, assets = module.get_model_and_assets()
        physics = module.Physics.from_xml_string(edit_xml(xml, xml_edits), assets)
        env = control.Environment(physics, env.task, time_limit=module._DEFAULT_TIME_LIMIT,
                                  control_timestep=env.control_timestep())
    for attr, value in task_attrs.items():
        if not hasattr(env.task, attr):
            raise RuntimeError(f"dm_control's {domain} task has no attribute {attr!r}; "
                               "the DMC-Subtle edits need updating")
        setattr(env.task, attr, value)
    return env, domain
