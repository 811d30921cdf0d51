"""Deployment helpers run from the checkout (`python -m deploy.certs`), Dockerfiles, compose file."""
