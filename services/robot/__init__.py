"""The robot agent: one robot runs the fleet's latest policy, safely, and is scored the way the paper is.

robot        the Robot interface (connect, observe, act, disconnect; specs known while disconnected;
             act returns the command really sent after the safety clamps), Observation, Command
safety       the safety rules as pure functions, and the per-rule intervention counter
twin         backend: the robot variant of the MuJoCo world, stepped at a fixed dt, stereo rendered
ur5          backend: two UR5 arms through ur_rtde; servo_loop is its servo process, peripherals its
             grippers, F/T sensors and stereo camera (the master rig's source drivers)
transitions  the subtask switching rule (gripper closure, wrist rotation, time budgets)
runtime      the paper's policy structure at 10 Hz over any Robot (reuses trainer.policy.Policy)
watcher      follows model announcements: fetch, verify, load; swaps only between episodes
agent        the `m2r robot` process: episodes, RobotStatus ~1 Hz, liveliness token
evaluate     `m2r eval`: seeded trials in the twin, per-subtask and cumulative success (Wilson 95 %)
ceiling      `m2r eval --ceiling`: the demonstrator, its replay, its demonstrations through the runtime
record       rollouts as MCAP shards (the demos' schemas) and a rerun recording
settings     the `[robot]` config section
"""
