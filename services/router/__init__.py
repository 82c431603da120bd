"""`m2r router`: a Zenoh router from the eclipse-zenoh library, the hub every service is a client of."""
