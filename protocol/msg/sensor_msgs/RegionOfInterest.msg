uint32 x_offset   # (pixels)
uint32 y_offset   # (pixels)
uint32 height     # (pixels)
uint32 width      # (pixels)
bool do_rectify
