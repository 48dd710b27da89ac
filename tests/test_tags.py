from vlmmpc.data.tags import description_flags, tags_from


def test_real_descriptions():
    assert description_flags("Night, after rain, many peds, PMD, ped with bag, jaywalker") == {
        "rain": False, "night": True, "intersection": False, "parking_lot": False}
    assert description_flags("Rain, night, intersection, following a car")["rain"]
    assert description_flags("Parking lot, parked cars, jaywalker, bendy bus")["parking_lot"]
    assert not description_flags("Parked truck, construction, turn left")["parking_lot"]
    assert description_flags("Wait at intersection, bicycle, large truck")["intersection"]
    assert not description_flags("Nightlife district, rainbow crossing")["night"]  # whole words only


def test_map_intersection_is_or_ed():
    assert tags_from("Following a car", map_intersection=True).intersection
    assert not tags_from("Following a car", map_intersection=False).intersection
    assert tags_from("Rain, night, intersection").cell == (True, True, True)


def test_rain_and_night_word_forms_and_after_anywhere_in_the_phrase():
    f = description_flags
    assert f("Rainy, nighttime drive")["rain"] and f("Rainy, nighttime drive")["night"]
    assert f("Raining, busy road")["rain"] and f("Nightfall, peds")["night"]
    assert not f("After heavy rain, wet road")["rain"] and not f("after the rain, puddles")["rain"]
    assert f("after sunset, rain")["rain"]  # "after" in another phrase does not count
