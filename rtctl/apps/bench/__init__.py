"""`rtctl bench`: performance against this machine's own limit, side by side in one run.

Every compared figure is a ratio of two measurements taken in the same run (these shared
machines drift between runs). Sections: wake-up jitter of the loop vs cyclictest, cycle
cost, reaction latency, top rate, telemetry, synthesis, bus load. Writes bench-report.json
and a markdown table; goals are reported as met / not met with the ratio, never asserted.
"""
