"""The paper's labelling workflow for real data (`m2r label`): mark the global→local switch by hand in a
few GraspCap episodes, train the classifier on them, auto-label the rest, list episodes whose labels
switch local→global for re-annotation. Simulated episodes carry ground-truth labels instead.

store       label files M2R_HOME/labels/<uid>.json (manual marks and auto labels)
classifier  train the global/local classifier on annotated episodes, apply it to the others
cli         `m2r label mark | show | train | auto | review`
"""
