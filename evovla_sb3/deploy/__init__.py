"""Deployment: AprilTag object poses (``tags``) and their simulated counterpart (``sim_tags``)."""
