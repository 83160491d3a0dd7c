"""The site safety service of a fleet: one process answers every robot's states with the map's
safety row and the inter-robot rows (shared.safety.fleet); docs/design/fleet.md."""
