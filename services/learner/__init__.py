"""learner service."""
