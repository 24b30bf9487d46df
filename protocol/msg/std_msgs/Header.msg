builtin_interfaces/Time stamp  # measurement time (sim time in lockstep)
string frame_id                # frame the data is expressed in: world_ned, body_frd, deck_frd, camera_optical
