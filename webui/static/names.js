// Names the page shows for the daemon's identifiers.

// The actuation methods (the daemon's [navigation] actuation): how the magnet moves the
// capsule in every phase.
export const ACTUATION_NAMES = {
  rrma: "RRMA: the magnet rocked \u00b190\u00b0",
  crma: "CRMA: the magnet turned continuously",
  dma: "DMA: the capsule dragged, the magnet still",
};

// The withdrawal methods (the daemon's "tf", "backward-ap", "teleop").
export const METHOD_NAMES = {
  tf: "trajectory following",
  "backward-ap": "backward AP",
  teleop: "tele-operation",
};
