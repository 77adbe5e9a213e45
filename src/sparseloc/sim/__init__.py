"""The proving ground: seeded cities (or dressed real Lanelet2 maps), drives, odometry, the
camera renderer, oracle perception, and writers of the real formats (Lanelet2, Lyft Level 5,
BDD100K). Entry points: :func:`sparseloc.sim.pipeline.simulate_drive_dataset` and
:func:`sparseloc.sim.pipeline.simulate_perception_dataset`."""
