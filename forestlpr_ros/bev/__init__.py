"""BEV density slices (paper Sec. 3.2): height-normalised points -> (S, G, G) images."""

from forestlpr_ros.bev.density import bev_counts, bev_slices, density_images

__all__ = ['bev_counts', 'bev_slices', 'density_images']
