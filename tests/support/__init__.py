"""Test support shared by the tests and the benchmarks: processes on loopback (swarm, fleet),
a MAVLink ground station, hostile-message makers, in-process harnesses, scenarios, strategies."""
