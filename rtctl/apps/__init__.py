"""The applications: the `rtctl` command line, the lockstep demo and the bench."""
