"""The simulated rig: physics, simulated CANopen devices, fault injection."""
