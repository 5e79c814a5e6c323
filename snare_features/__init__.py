"""snare-feat: encode SNARE views and annotations with open_clip once, into a shared Zarr feature store."""
