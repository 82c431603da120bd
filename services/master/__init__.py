"""The master-rig agent: reads a rig, stamps and sequences every sample, spools and publishes it."""
