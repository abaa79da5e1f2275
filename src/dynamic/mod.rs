//! Dynamic-scene analysis (D²USt3R §4): pose, pointmap flow, dynamic and occlusion masks, SDAP.
