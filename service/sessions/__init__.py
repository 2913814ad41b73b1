"""Recording sessions, one per cooldown, and the coil-by-coil recordings uploaded into them."""
