builtin_interfaces/Time clock  # current sim time
