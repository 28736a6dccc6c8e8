#pragma once
// Intentionally empty: see ../README.md (only declarations ProcessGroupGloo.hpp needs).
