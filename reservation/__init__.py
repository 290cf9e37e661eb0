"""voronav reservation: the corridor reservation table and its service."""
