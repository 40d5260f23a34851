"""The HTTP service: /adapt stores a user's embedding, /predict serves next positions."""
