"""Running a site: loop, clocks, codec, links, safety, monitoring, config, CLI."""
