"""The runtime: the control loop, its supervisor and estimators, SYNC pairing, the daemon
that assembles them with the drivers, the control socket, real-time set-up, the service's
lifetime and the gain store the daemon loads from."""
