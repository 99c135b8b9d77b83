"""The lab cart's tick layout, for tests that build or check records by hand."""

from logs.tickcodec import message_size, schema_data
from rigs.cart import LabCartRig
from rigs.cart.config import PlantParams
from rigs.schema import tick_schema

CART_SCHEMA = tick_schema(LabCartRig(PlantParams()))
TICK_DTYPE = CART_SCHEMA.dtype
TICK_FIELDS = CART_SCHEMA.fields
TICK_FIELD_NAMES = CART_SCHEMA.names
CONTROL_FIELDS = CART_SCHEMA.control_fields
TICK_SCHEMA_DATA = schema_data(CART_SCHEMA.fields)
TICK_MESSAGE_SIZE = message_size(CART_SCHEMA.fields)
FIELD_INDEX = {name: i for i, name in enumerate(CONTROL_FIELDS)}
