"""What a car knows of the others: noisy, lossy sensors (:mod:`.sensing`) and filterpy
trackers (:mod:`.estimation`, with the filter models of :mod:`.filters`)."""
