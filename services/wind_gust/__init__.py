"""wind-gust: an optional service publishing a disturbance force that the vehicle plant adds to Delta."""

from services.wind_gust.gust import Gust, GustParams

__all__ = ["Gust", "GustParams"]
