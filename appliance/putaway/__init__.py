"""Put-away (issue 20): find the rack beam a pallet is set down on, and check that the volume it goes into is free.

Its own small pipeline beside the pick estimator, on the same levelled depth frame:

- :mod:`.points` — the frame's points in the level frame, once, for both checks;
- :mod:`.rack` — the front beam (its front face, top edge, extent), the uprights beside the bay, the beam's pose
  in the vehicle frame, the bay's clear width and the drop point;
- :mod:`.volume` — points inside a box after outlier rejection, and how much of the box was seen (ray cast):
  free / occupied / unknown;
- :mod:`.boxes` — the box convention both share with the simulator's truth;
- :mod:`.stage` — one frame through either mode, as the loop and ``palletd replay --mode`` run it.
"""
