"""The physical world of a trial: the pybullet client and its bodies (:mod:`.world`), the
tracks and their lane geometry (:mod:`.track`, :mod:`.geometry`), the car body
(:mod:`.vehicle`), its low-level control (:mod:`.lowlevel`) and top-down pictures
(:mod:`.render`)."""
