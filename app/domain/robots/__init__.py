"""Robot models: pure kinematics, joint names, limits and speeds. One module per robot; a task
names the robot it is for, and everything else (the controller, the BC policy's squashing,
the exports) takes the joints from there."""
