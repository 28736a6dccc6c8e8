#pragma once
// Declarations only (see ../README.md): ProcessGroupGloo.hpp holds these behind smart pointers.
namespace gloo {
namespace transport {
class Device;
class UnboundBuffer;
} // namespace transport
} // namespace gloo
