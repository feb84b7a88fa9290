"""The robot application: perception of the performer, the Nao over NAOqi or simulated, the
safety layer, and the imitation and recording loops built on the core."""
