"""Linux input-event key codes (include/uapi/linux/input-event-codes.h) a foot pedal may send, by name.

Stdlib only: the settings validate key names with this table while the config loads.
"""

from __future__ import annotations

EV_KEY = 1  # event type of key and button presses


def _row(first_code: int, names: str) -> dict[str, int]:
    return {f"KEY_{name}": first_code + i for i, name in enumerate(names.split())}


KEY_CODES: dict[str, int] = {
    "KEY_ESC": 1,
    **_row(2, "1 2 3 4 5 6 7 8 9 0 MINUS EQUAL BACKSPACE TAB"),
    **_row(16, "Q W E R T Y U I O P LEFTBRACE RIGHTBRACE ENTER LEFTCTRL"),
    **_row(30, "A S D F G H J K L SEMICOLON APOSTROPHE GRAVE LEFTSHIFT BACKSLASH"),
    **_row(44, "Z X C V B N M COMMA DOT SLASH RIGHTSHIFT KPASTERISK LEFTALT SPACE CAPSLOCK"),
    **_row(59, "F1 F2 F3 F4 F5 F6 F7 F8 F9 F10"),
    "KEY_F11": 87,
    "KEY_F12": 88,
    **_row(102, "HOME UP PAGEUP LEFT RIGHT END DOWN PAGEDOWN INSERT DELETE"),
    **_row(163, "NEXTSONG PLAYPAUSE PREVIOUSSONG"),
    **_row(183, "F13 F14 F15 F16 F17 F18 F19 F20 F21 F22 F23 F24"),
    "BTN_LEFT": 0x110,
    "BTN_RIGHT": 0x111,
    "BTN_MIDDLE": 0x112,
}
KEY_NAMES: dict[int, str] = {code: name for name, code in KEY_CODES.items()}


def key_code(name: str) -> int:
    """The code of a key given by name ("KEY_B") or by number ("48"); ValueError when neither."""
    if name in KEY_CODES:
        return KEY_CODES[name]
    if name.isdigit() and 0 < int(name) < 0x300:
        return int(name)
    raise ValueError(f"unknown key {name!r}: use a name such as KEY_A, KEY_PAGEDOWN, BTN_LEFT, or a code")


def key_name(code: int) -> str:
    return KEY_NAMES.get(code, f"key {code}")
