"""UR-family kinematics from the published DH tables: FK, IK, and the paper's 7-D / 10-D state."""
