"""The one MAVLink adapter of the project: the dialect and codec with signing (`codec`), the
autopilots' mode tables (`modes`), pure message <-> state converters (`messages`), and the
agent's connection to its autopilot (`link`). The SITL and the ground station use it too;
nothing else imports pymavlink."""
