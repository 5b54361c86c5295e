//! End-to-end tests of the odometry on the rendered test corridor.
