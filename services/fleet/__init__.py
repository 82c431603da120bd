"""`m2r up`: the whole fleet on one machine, each service its own process, all on loopback."""
