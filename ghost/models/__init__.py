"""The four GHOST networks, one file each, named as in the paper (Sec. 3.2-3.5); `registry` maps stage names to them."""
