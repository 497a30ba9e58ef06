"""Pictures of runs and of the twin (matplotlib, one shared style): superposition, tip path,
curves against speed. The data behind each picture is computed apart from its drawing
(`shapes`, `curves`), so tests check the data and the report reuses both."""
