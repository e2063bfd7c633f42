//! Franka FR3 kinematics, calibration frames, grasp plans, the `Robot` trait and episode logging.
//! Not implemented yet: this crate only holds its place in the workspace layout.
