"""The numpy core both sides share: model cards, pose formats and frames, angles, kinematics, calibration math."""
