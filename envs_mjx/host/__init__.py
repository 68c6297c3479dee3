"""Environments that step outside JAX: a robot's driver, MuJoCo's own simulator and renderer.

    interface.py        HostEnv: what a driver implements (numpy in, numpy out), Observation,
                        FrameDropped; get_state / set_state make it replayable
    bridge.py           HostGoalEnv: a HostEnv as a GoalEnvProtocol env, through host callbacks
                        inside the learner's jitted program (nothing of the algorithm twice)
    control_loop.py     FixedRateLoop: a driver at a fixed control rate; late steps and dropped
                        frames counted in the metrics, too many dropped frames stop the run
    mujoco_scene.py     MuJoCoDoor: Visual Door on mujoco.mj_step and mujoco.Renderer
    simulated_robot.py  SimulatedDoorRobot: that door behind a driver's interface, with
                        injected latency, slow steps, dropped frames and one fault

`python -m experiments.external` trains on them; docs/external_envs.md is the driver author's guide.
"""
