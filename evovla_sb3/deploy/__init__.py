"""Deployment: the robot interface (``robot``), the safety monitor (``safety``), AprilTag object
poses (``tags``, ``provider``) and their simulated counterpart (``sim_tags``)."""
