"""The FastAPI augmentation service."""
