"""Session stores behind one SessionStore protocol: in memory, or in Redis for several workers or replicas."""
