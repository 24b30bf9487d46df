"""wind-gust: an optional service publishing a disturbance force that the vehicle plant adds to Delta."""
