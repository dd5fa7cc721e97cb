"""Flight logs (MCAP) after the flight: reading, review, report, plots and salvage.

reader    the one lenient MCAP reader (records in file order, chunks expanded, damage counted)
recover   a complete copy of a file whose recorder was killed (`meca log recover`)
columns   messages decoded by the protocol's decoder into numpy columns per topic
flight    `read_flight`: a file into a `Flight` (columns, metadata, warnings)
setup     the mission setup from the metadata (`Setup`)
analysis  per-frame assignment, success, group errors and gaps (`FrameAnalysis`)
verdicts  the missions of a flight and their recomputed outcome against the live one
metrics   contacts, mocap health, command latency, HOLD/ESTOP episodes
review    `review`: all of it as one `Review` (`meca log review --json`)
report    `format_report`: the text `meca log review` prints
plots     `plot_review`: the figures of `meca log review --plot`
"""
