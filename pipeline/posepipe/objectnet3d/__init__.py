"""The ObjectNet3D data set (Xiang et al., ECCV 2016): its layout, records, CAD models and splits."""
