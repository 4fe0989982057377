"""The simulated world, shared by mocap_sim (the service) and the in-process fleet runner: PyBullet
bodies (TurtleBot3, Laikago), each base's firmware, the localisation model and its frames. Not a
service: no Zenoh here."""
