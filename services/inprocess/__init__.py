"""In-process fleet runners (no Zenoh): the real cores over the simulated world."""
