"""Weights between processes: the versioned weight store in Redis and a private redis-server."""
