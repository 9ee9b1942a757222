"""The robots' side: vectorised FastSLAM, SE(2) frames, association and consensus."""
