"""sim_robot: the pybullet stand-in for the Kinova Gen3 (efforts in, joint state out, snapshots)."""
