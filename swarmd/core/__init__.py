"""The pure core: no clock, no socket, no logging, no asyncio. Time is an argument."""
